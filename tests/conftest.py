import os
import subprocess
import sys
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


def run_cli(*args, env=None, cwd=None, timeout=120) -> subprocess.CompletedProcess:
    """`python -m omp_bench.cli ARGS` in a fresh interpreter, as a user runs it (output captured as text)."""
    return subprocess.run([sys.executable, "-m", "omp_bench.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout)


@pytest.fixture(scope="session")
def cli():
    """run_cli, for the tests that drive the command line."""
    return run_cli


def make_tiny_unet(cond_dim: int = 2, down_dims=(16, 32), uses_r: bool = True, **kw):
    """A ConditionalUnet1D of a few thousand weights for 4-dim action chunks, seeded: the same net every call."""
    import torch

    from omp_bench.model.unet1d import ConditionalUnet1D

    torch.manual_seed(0)
    return ConditionalUnet1D(4, cond_dim, tuple(down_dims), kernel_size=3, n_groups=4, step_embed_dim=16,
                             blocks_per_stage=1, mid_blocks=1, use_r_embedding=uses_r, **kw)


@pytest.fixture(scope="session")
def tiny_unet():
    """make_tiny_unet, for the objective tests that train or differentiate a real (tiny) UNet."""
    return make_tiny_unet
