"""An evaluation worker's start-up: its environment factory imports no torch in the worker, and in the process
that makes the vector env it builds the spaces alone, no simulator and no renderer (run/env_worker.py)."""
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import pytest

from omp_bench.core.config import resolve
from omp_bench.run import env_worker

WORKER = """
import pickle, sys
factory = pickle.loads(sys.stdin.buffer.read())
env = factory()
env.reset(seed=3)
obs, reward, *_ = env.step(env.action_space.sample())
imported = sorted(m for m in ("torch", "mujoco") if m in sys.modules)
print(type(env.unwrapped).__name__, obs["point_cloud"].shape, imported)
env.close()
"""


def test_a_worker_builds_its_environment_without_importing_torch():
    """Fails on the factory before run/env_worker (a partial of run.vector_eval._worker_env): unpickling it in the
    worker imported vector_eval, and with it torch."""
    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke")
    factory = env_worker.worker_factories(cfg, 1)[0]
    out = subprocess.run([sys.executable, "-c", WORKER], input=pickle.dumps(factory), capture_output=True,
                         timeout=120)
    assert out.stdout.decode().split("\n")[0] == "PointCloudTaskEnv (128, 6) ['mujoco']", out.stderr.decode()[-2000:]


@pytest.mark.parametrize("task, frame", [("metaworld-reach", "reference"), ("metaworld-reach", "world"),
                                         ("adroit-hammer", "reference")])
def test_the_factory_in_its_own_process_gives_the_real_environments_spaces_alone(task, frame):
    cfg = resolve("omp-dde", task, 0, "smoke", {"env": {"pc_frame": frame, "image_size": 32}})
    stand_in = env_worker.worker_factories(cfg, 1)[0]()  # what AsyncVectorEnv builds in this process
    assert not hasattr(stand_in, "env")  # no simulator, no renderer
    real = gymnasium.make(f"omp_bench/{task}", **env_worker.env_settings(cfg))
    try:
        assert stand_in.observation_space == real.observation_space
        assert stand_in.action_space == real.action_space
    finally:
        real.close()
        stand_in.close()


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.slow
def test_sigterm_on_reeval_closes_its_workers_and_exits_130(tmp_path, tiny_run):
    """Fails before reeval stopped on signals: SIGTERM killed the command (exit -15) in the middle of its
    evaluation, its environments never closed."""
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    proc = subprocess.Popen([sys.executable, "-m", "omp_bench.cli", "reeval", "--run", str(run_dir), "--episodes",
                             "400", "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and len([c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]) < 2:
        time.sleep(0.5)
    workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
    assert len(workers) == 2, "the evaluation workers did not start"
    time.sleep(3)  # into the episodes
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("stopped by SIGTERM")
    assert not [w for w in workers if Path(f"/proc/{w}").exists() and "spawn_main" in _cmdline(w)]
