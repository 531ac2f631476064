import os
import warnings

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")


@pytest.fixture(scope="session", autouse=True)
def _cache(tmp_path_factory):
    """Every test shares one demo cache (CI points it inside the clone); never the user's own."""
    if "OMP_BENCH_CACHE" not in os.environ:
        os.environ["OMP_BENCH_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def smoke_dataset():
    """Two real expert episodes of metaworld-drawer-close (the smoke profile's demo settings)."""
    from omp_bench.core.config import resolve
    from omp_bench.data.demos import DemoSettings, ensure

    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke")
    return ensure(DemoSettings.from_run(cfg))
