"""`omp-bench run --executor ray --ray-address ...` against a real Ray cluster started with `ray start --head`
(on 127.0.0.1, 2 CPUs and one declared GPU: there is no GPU here, so the GPU is tested as the resource request
and the CUDA_VISIBLE_DEVICES Ray hands the run, which trains on the CPU it names: given a GPU, `auto` would refuse
to fall back to the CPU)."""
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from conftest import eval_epochs, omp_bench, poll, status_of, wait_until

TASK = "metaworld-drawer-close"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if text.encode() in (p / "cmdline").read_bytes():
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


@pytest.fixture(scope="module")
def ray_head():
    """A Ray head on this machine, in the foreground (--block) in a session of its own, so that it and every
    process it started can be stopped by PID at the end (`ray stop` would stop every Ray on the machine)."""
    ray_cli = Path(sys.executable).with_name("ray")
    if not ray_cli.exists():
        pytest.skip("no ray command next to this Python")
    temp = tempfile.mkdtemp(prefix="rh", dir="/tmp")  # Ray's socket paths must be short
    port = _free_port()
    head = subprocess.Popen([str(ray_cli), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
                             f"--port={port}", "--num-cpus=2", "--num-gpus=1", "--include-dashboard=false",
                             "--object-store-memory=100000000", f"--temp-dir={temp}", "--disable-usage-stats"],
                            stdout=open(Path(temp) / "head.log", "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    address = f"127.0.0.1:{port}"
    log = Path(temp) / "head.log"
    try:
        def started() -> bool:  # `ray start --block` says so once its address is written, then blocks
            if head.poll() is not None:
                pytest.fail(f"ray start exited with {head.returncode}:\n{log.read_text()[-3000:]}")
            return "will now block forever" in log.read_text()

        def up() -> bool:  # and a driver sees the head's 2 CPUs
            try:
                probe = subprocess.run([sys.executable, "-c", f"import ray; ray.init(address='{address}', "
                                        "log_to_driver=False); print(ray.cluster_resources()['CPU'])"],
                                       capture_output=True, text=True, timeout=300)
            except subprocess.TimeoutExpired:  # a loaded machine: ask again until the deadline
                return False
            return probe.returncode == 0 and probe.stdout.strip().endswith("2.0")
        # deadlines far beyond the idle machine's seconds: on a loaded one the head starts as slowly as it must
        wait_until(started, 300, "the Ray head to start (its log)", every=0.5)
        wait_until(up, 300, "a driver to see the Ray head's CPUs")
        yield address
    finally:
        _stop_group(head)
        if not poll(lambda: not _processes_mentioning(temp), 60, every=0.2):  # the head's session gone
            for pid in _processes_mentioning(temp):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        subprocess.run(["rm", "-rf", temp])


def _stop_group(head: subprocess.Popen) -> None:
    """SIGTERM to the head's session, SIGKILL if it is still there after a generous grace; waits for it."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(head.pid, signal.SIGTERM)
    try:
        head.wait(timeout=60)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGKILL)
        head.wait()


@pytest.mark.timeout(1800)  # the fixture's start counts too: minutes at most on a loaded machine, seconds idle
def test_ray_cluster_by_address_worker_killed_then_resumed_with_a_gpu_request(tmp_path, ray_head):
    results = tmp_path / "runs"
    epochs, every = 30, 10
    args = ["run", "--tasks", TASK, "--methods", "mp1", "--seeds", 0, "--profile", "smoke", "--set",
            "eval.episodes=1", "--set", f"train.epochs={epochs}", "--set", f"train.eval_every={every}", "--set",
            "train.checkpoint_every=2", "--results", results, "--experiment", "ray", "--executor", "ray",
            "--ray-address", ray_head, "--gpus", 1,
            "--set", "train.device=cpu"]  # the declared GPU is no CUDA device: auto would refuse the CPU
    run = results / "ray" / "mp1" / TASK / "seed0"
    sweep = subprocess.Popen([sys.executable, "-m", "omp_bench.cli", *map(str, args)], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: status_of(run).get("state") == "running" and (status_of(run).get("epoch") or 0) >= 5,
                   600, "the run to pass epoch 5")
        os.kill(int(status_of(run)["pid"]), signal.SIGKILL)  # the worker itself, by its own PID
        out, _ = sweep.communicate(timeout=600)  # it ends once it sees its worker's end
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 1, out
    assert status_of(run)["state"] == "failed" and "SIGKILL" in status_of(run)["error"], status_of(run)
    assert status_of(run)["gpus"] == "0"  # Ray granted the one GPU the run asked for

    again = omp_bench(*args).stdout
    assert "1 to resume" in again and "1 done, 0 failed" in again, again
    assert status_of(run)["state"] == "done"
    assert eval_epochs(run) == list(range(0, epochs + 1, every))  # each evaluation exactly once
    assert "resuming at epoch" in (run / "worker.log").read_text()


def test_a_plugin_method_from_the_working_directory_trains_in_a_ray_task(tmp_path, ray_head, smoke_dataset):
    """A method named module:Class, found only in the sweep's working directory, is imported again by the run's
    worker under Ray, whose processes neither start there nor inherit our environment: omp-bench put the folder
    in PYTHONPATH, which it sends with the task (executors.RUN_ENV)."""
    plugin_dir = Path(__file__).parents[1] / "methods" / "plugin"
    results = tmp_path / "runs"
    args = ["run", "--tasks", TASK, "--methods", "omp_toy_flow:ToyFlow", "--seeds", 0, "--profile", "smoke",
            "--set", "train.epochs=1", "--set", "eval.episodes=1", "--set", f"data.dataset={smoke_dataset}",
            "--set", "env.episode_length=10", "--results", results, "--experiment", "plugin",
            "--executor", "ray", "--ray-address", ray_head, "--gpus", 0]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([str(Path(sys.executable).parent / "omp-bench"), *map(str, args)], capture_output=True,
                         text=True, timeout=600, cwd=plugin_dir, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    done = results / "plugin" / "omp_toy_flow:ToyFlow" / TASK / "seed0"
    assert status_of(done)["state"] == "done" and status_of(done)["nfe"] == 2
    assert eval_epochs(done) == [0, 1]
