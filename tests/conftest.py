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
        # under pytest-xdist each worker has its own basetemp below one shared folder: the workers share the cache
        # there (demo generation takes a file lock), so a dataset is made once per session, not once per worker
        shared = tmp_path_factory.getbasetemp()
        if os.environ.get("PYTEST_XDIST_WORKER"):
            shared = shared.parent
        os.environ["OMP_BENCH_CACHE"] = str(shared / "cache")
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def smoke_dataset():
    """Two real expert episodes of metaworld-drawer-close (the smoke profile's demo settings)."""
    from omp_bench.core.config import resolve
    from omp_bench.data.demos import DemoSettings, ensure

    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke")
    return ensure(DemoSettings.from_run(cfg))


@pytest.fixture(scope="session")
def tiny_run(smoke_dataset, tmp_path_factory):
    """A trained run folder in seconds (2 steps of the smoke network, 10-step episodes), for the commands that
    read one (reeval and its benchmark). Tests copy it or only read it."""
    from omp_bench.core import config
    from omp_bench.run import train

    cfg = config.resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", {
        "data": {"dataset": str(smoke_dataset)}, "env": {"episode_length": 10}, "eval": {"episodes": 1},
        "train": {"epochs": 1, "steps_per_epoch": 2}})
    run_dir = tmp_path_factory.mktemp("tiny") / "run"
    train.train_run(cfg, run_dir, show_progress=False)
    return run_dir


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
    if os.environ.get("PYTEST_XDIST_WORKER"):  # the xdist workers already fill the cores: one case at a time
        workers = 1
    pool = ThreadPoolExecutor(workers)
    request.addfinalizer(lambda: pool.shutdown(cancel_futures=True))
    return {v: pool.submit(work, v, factory.mktemp("case")) for v in dict.fromkeys(values)}


@pytest.fixture(scope="session")
def run_ahead():
    """_run_ahead, for the module fixtures of the tests that run many short CLI subprocesses."""
    return _run_ahead


def make_robot_arrays(rows=(20, 14), points=128, channels=3, action=7, state=5, seed=0) -> dict:
    """A robot's recording as plain arrays: float64 values, episode ends as int32 (as a recorder may keep them),
    so the converter's casts are exercised."""
    import numpy as np

    rng = np.random.default_rng(seed)
    n = sum(rows)
    return {"point_cloud": rng.normal(size=(n, points, channels)), "state": rng.normal(size=(n, state)),
            "action": rng.uniform(-1, 1, size=(n, action)),
            "episode_ends": np.cumsum(rows).astype(np.int32)}


@pytest.fixture(scope="session")
def robot_arrays():
    """make_robot_arrays, for the tests of datasets without a simulator (docs/data.md)."""
    return make_robot_arrays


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


def make_trained_looking_policy(method: str, overrides: dict | None = None):
    """A smoke-size policy (metaworld-reach's sizes) with fitted normalisers and weights moved away from any fresh
    initialisation: (cfg, policy in eval mode). `overrides`: config sections, e.g. {"objective": {...}}."""
    import torch

    from omp_bench.core.config import resolve
    from omp_bench.model.policy import build_policy

    cfg = resolve(method, "metaworld-reach", 0, "smoke", overrides)
    policy = build_policy(cfg, action_dim=4, state_dim=9, device="cpu")
    gen = torch.Generator().manual_seed(1)
    policy.fit_normalizers(torch.rand(50, 4, generator=gen) * 2 - 1, torch.rand(50, 9, generator=gen),
                           torch.rand(50, 32, 3, generator=gen))
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    return cfg, policy.eval()


@pytest.fixture(scope="session")
def trained_looking_policy():
    """make_trained_looking_policy, for the tests of exporting and loading a policy."""
    return make_trained_looking_policy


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


# what differs between two runs of the same training: wall-clock times
WALL_CLOCK = {"time", "eval_seconds", "seconds_per_step"}


def _differences(a, b, where: str, atol: float) -> list[str]:
    """Where two checkpoint values (nested dicts, lists, tensors, numbers) differ: tensors bit for bit when atol is
    0, else to `atol`; everything else equal."""
    import torch

    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        same = a.shape == b.shape and a.dtype == b.dtype and (
            torch.equal(a, b) if atol == 0 or not a.is_floating_point() else torch.allclose(a, b, rtol=0, atol=atol))
        return [] if same else [where]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{where} keys {sorted(map(str, a))} != {sorted(map(str, b))}"]
        return [d for k in a for d in _differences(a[k], b[k], f"{where}.{k}", atol)]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{where} length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{where}[{i}]", atol)]
    if isinstance(a, float) and isinstance(b, float) and atol:
        return [] if abs(a - b) <= atol else [f"{where}: {a!r} != {b!r}"]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def assert_same_training(run: "Path", reference: "Path", atol: float = 0.0) -> None:
    """`run` (interrupted and resumed) ended where `reference` (the same config, never interrupted) did: the same
    latest.pt (weights, EMA, optimiser and scheduler state, RNG streams, counters: both runs need
    train.keep_resume_state=true, or a finished run keeps only its bookkeeping there), the same exported weights, and
    the same eval.jsonl and train.jsonl lines but for their wall-clock times. atol 0: bit for bit (a deterministic
    CPU step); otherwise float tensors to atol."""
    from pathlib import Path

    import torch
    from safetensors.torch import load_file

    from omp_bench.core import rundir, store

    run, reference = Path(run), Path(reference)
    latest = [torch.load(rundir.checkpoint_file(d, "last"), weights_only=True) for d in (run, reference)]
    assert all("optimizer" in ck for ck in latest), "train.keep_resume_state=true keeps the state to compare"
    exports = [load_file(str(rundir.export_dir(d) / rundir.EXPORT_WEIGHTS)) for d in (run, reference)]
    logs = [[[{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in store.read_jsonl(log(d))]
             for d in (run, reference)] for log in (rundir.eval_log, rundir.train_log)]
    wrong = _differences(*latest, "latest.pt", atol) + _differences(*exports, "export", atol)
    wrong += [d for name, pair in zip(("eval.jsonl", "train.jsonl"), logs) for d in _differences(*pair, name, atol)]
    assert not wrong, wrong[:10]
    assert logs[1][0], "no training line to compare"
    evaluates = rundir.read_config_dict(run)["eval"].get("enabled", True)  # false: no evaluation line to have
    assert logs[0][0] or not evaluates, "no evaluation line to compare"


@pytest.fixture(scope="session")
def same_training():
    """assert_same_training, for the tests that interrupt and resume a run."""
    return assert_same_training
