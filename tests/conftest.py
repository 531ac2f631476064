import os
import subprocess
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# one thread per process: the tests' processes (pytest, its CLIs, their runs) share this machine's cores, and a run
# otherwise takes all of them (omp_bench.core.cores); tests that give a run more cores set it themselves
os.environ["OMP_BENCH_CORES"] = "1"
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


def _run_ahead(request, test_name: str, param: str, work, workers: int = 2) -> dict:
    """For a parametrized test whose cases each wait on one CLI subprocess: start `work(value, folder)` for the
    `param` value of every case of `test_name` (in request's module) selected in this session, each with a fresh
    folder of its own, `workers` at a time on a thread pool, so the CI machine's second core is not idle while the
    other waits. Returns {value: Future} (lists as tuples); each case then asserts on its own result. Call it from
    a module-scoped fixture. The folders are made here, in the main thread (tmp_path_factory is not thread-safe)."""
    values = []
    for item in request.session.items:
        if item.module is request.module and getattr(item, "originalname", None) == test_name:
            value = item.callspec.params[param]
            values.append(tuple(value) if isinstance(value, list) else value)
    factory = request.getfixturevalue("tmp_path_factory")
    pool = ThreadPoolExecutor(workers)
    request.addfinalizer(lambda: pool.shutdown(cancel_futures=True))
    return {v: pool.submit(work, v, factory.mktemp("case")) for v in dict.fromkeys(values)}


@pytest.fixture(scope="session")
def run_ahead():
    """_run_ahead, for the module fixtures of the tests that run many short CLI subprocesses."""
    return _run_ahead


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


@pytest.fixture
def tmpfs():
    """mount(folder, size_mib) -> folder, a real tmpfs of that size, for the tests of a full disk (mounted again:
    resized, its files kept); every one is unmounted at the end. Needs root: skipped where mounting is refused."""
    mounted = []

    def mount(where, size_mib: int):
        where.mkdir(parents=True, exist_ok=True)
        option = f"remount,size={size_mib}m" if where in mounted else f"size={size_mib}m"
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", option, "tmpfs", str(where)], capture_output=True,
                                text=True)
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root): {result.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in dict.fromkeys(mounted):
        subprocess.run(["umount", str(where)], check=True)
