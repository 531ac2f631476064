import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import pytest

from omp_bench.sweep import executors
from omp_bench.core import cores, rundir, store
from omp_bench.run import worker
from omp_bench.sweep import handles, launcher
from omp_bench.sweep import sweeper as sweep
from omp_bench.core.errors import UserError


class Recorder(launcher.Callback):
    """The launcher's callback, noting how many runs were running at each poll."""

    def __init__(self):
        self.running = []

    def on_poll(self, active, ended):
        self.running.append(len(active))


def write_env(run_dir: Path) -> list[str]:
    """A tiny real worker: records the environment the pool gave it (instead of training), and that it is done."""
    code = ("import json, os, sys, time; from omp_bench.core import rundir; time.sleep(0.3); json.dump({k: "
            "os.environ.get(k) for k in ('CUDA_VISIBLE_DEVICES', 'MUJOCO_EGL_DEVICE_ID', 'OMP_NUM_THREADS')}, "
            "open(sys.argv[1] + '/env.json', 'w')); rundir.write_status(sys.argv[1], state='done')")
    return [sys.executable, "-c", code, str(run_dir)]


def write_threads(run_dir: Path) -> list[str]:
    """A tiny real worker: records the cores it was given, which a run's torch threads follow (core/cores.py)."""
    code = ("import json, sys; from omp_bench.core import cores, rundir; "
            "json.dump(cores.given(), open(sys.argv[1] + '/threads.json', 'w')); "
            "rundir.write_status(sys.argv[1], state='done')")
    return [sys.executable, "-c", code, str(run_dir)]


def test_a_runs_threads_follow_the_cores_it_is_given(tmp_path, monkeypatch):
    """Fails on the code before core/cores.py: every run trained on one thread while the other cores idled."""
    monkeypatch.delenv("OMP_BENCH_CORES")  # conftest's one thread per test process: here the machine gives
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)  # a 2-core machine
    dirs = folders(tmp_path, 3)
    alone, shared = dirs[:1], dirs[1:]
    launcher.drive(launcher.InFlight(executors.LocalExecutor(workers=1, gpus=[], command=write_threads), alone),
                   Recorder(), {})
    launcher.drive(launcher.InFlight(executors.LocalExecutor(workers=2, gpus=[], command=write_threads), shared),
                   Recorder(), {})
    assert json.loads((alone[0] / "threads.json").read_text()) == 2  # one run: both cores
    assert [json.loads((d / "threads.json").read_text()) for d in shared] == [1, 1]  # two at once: one each
    import torch

    monkeypatch.setenv("OMP_BENCH_CORES", "2")
    try:
        assert cores.use(None) == torch.get_num_threads() == 2  # as train_run and reeval set them
        assert cores.use(3) == torch.get_num_threads() == 3  # a config's train.threads wins
    finally:
        torch.set_num_threads(1)  # the rest of the suite: one thread


def folders(tmp_path, n):
    dirs = [tmp_path / f"r{i}" for i in range(n)]
    for d in dirs:
        d.mkdir()
    return dirs


def test_the_launcher_keeps_to_workers_and_each_run_gets_a_gpu_and_one_thread(tmp_path):
    dirs = folders(tmp_path, 4)
    exe = executors.LocalExecutor(workers=2, gpus=["3", "5"], command=write_env)
    watch, states = Recorder(), {}
    launcher.drive(launcher.InFlight(exe, dirs), watch, states)
    assert max(watch.running) == 2  # never more than `workers` at once, and as many as that
    assert states == {d: "done" for d in dirs}  # the worker's exit code read by worker.outcome
    envs = [json.loads((d / "env.json").read_text()) for d in dirs]
    assert {e["CUDA_VISIBLE_DEVICES"] for e in envs} == {"3", "5"}
    assert all(e["OMP_NUM_THREADS"] == "1" for e in envs)  # the EGL device: the worker's (envs.egl_device)
    cpu = executors.LocalExecutor(gpus=[], command=write_env)
    assert cpu.workers == cpu.max_in_flight == 1  # no GPU: one at a time unless --workers says otherwise
    [handle] = cpu.submit([dirs[0]])
    wait_until(handle.done, 60)
    assert handle.exit_code() == 0
    assert json.loads((dirs[0] / "env.json").read_text())["CUDA_VISIBLE_DEVICES"] == \
        os.environ.get("CUDA_VISIBLE_DEVICES")  # left as it was
    assert executors.LocalExecutor(gpus=["0", "1", "2"]).workers == 3  # one per GPU by default


def wait_until(predicate, timeout):
    deadline = time.time() + timeout
    while not predicate():
        if time.time() > deadline:
            pytest.fail(f"not true after {timeout} s: {predicate}")
        time.sleep(0.1)


def test_a_stop_cancels_the_running_workers_at_once_and_submits_nothing_more(tmp_path):
    dirs = folders(tmp_path, 3)
    sleeper = "import pathlib, sys, time; pathlib.Path(sys.argv[1], 'ready').touch(); time.sleep(60)"
    exe = executors.LocalExecutor(workers=2, gpus=[], command=lambda d: [sys.executable, "-c", sleeper, str(d)])
    flight = launcher.InFlight(exe, dirs)
    flight.top_up()
    assert [h.run_dir for h in flight.live] == dirs[:2] and flight.running() == set(dirs[:2])
    wait_until(lambda: all((d / "ready").exists() for d in dirs[:2]), 60)  # both asleep: SIGINT ends the sleep
    t0 = time.time()
    stopped = flight.stop()
    # both asked with SIGINT and ended by it (Python exits by the signal: -2), none waited out and killed (-9)
    assert stopped == {dirs[0]: -signal.SIGINT, dirs[1]: -signal.SIGINT} and not flight
    assert time.time() - t0 < handles.STOP_GRACE_S  # a wide margin: under one grace, let alone two
    assert not (dirs[2] / "worker.log").exists()  # the waiting run never started


@pytest.mark.slow
def test_a_local_handle_on_a_real_run_cancelled_and_failed(tmp_path, smoke_dataset):
    """The handle contract on real workers: its pid and folder, no exit code while it runs, cancel() records
    `stopped` on disk (exit 130), and a run that fails (a corrupt checkpoint to resume from) exits 1."""
    spec, runs = smoke_runs(tmp_path, [0, 1], "handles", epochs=1000)
    sweep.prepare(runs, spec)
    broken = runs[1].dir / "checkpoints" / "latest.pt"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"not a checkpoint")
    exe = executors.LocalExecutor(gpus=[])
    running, failing = exe.submit([r.dir for r in runs])
    assert running.run_dir == runs[0].dir and running.job_id == str(running.pid) and running.pid > 0
    assert running.exit_code() is None and not running.done() and running.running()
    wait_until(lambda: rundir.read_status(runs[0].dir).get("state") == "running", 60)
    assert running.exit_code() is None
    running.cancel()
    assert running.done() and running.exit_code() == worker.EXIT_STOPPED
    assert rundir.read_status(runs[0].dir)["state"] == "stopped"
    assert rundir.read_status(runs[0].dir)["error"] == "stopped by SIGINT"  # the worker said so, not outcome()
    wait_until(failing.done, 120)
    assert failing.exit_code() == worker.EXIT_FAILED
    assert rundir.read_status(runs[1].dir)["state"] == "failed"
    assert worker.outcome(runs[1].dir, failing.exit_code()) == "failed"


@pytest.mark.parametrize("name, module", [("slurm", "submitit"), ("ray", "ray")])
def test_missing_optional_backend_is_a_clear_error(tmp_path, monkeypatch, name, module):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    with pytest.raises(UserError, match=rf"--executor {name} needs the {module} package: pip install "
                                        rf"'omp-bench\[{name}\]'"):
        executors.make(name, folder=tmp_path)


# an unknown executor and --workers 0: refused at planning, tests/test_bad_input.py (`run --dry-run`)


# -- the same smoke sweep through submitit and Ray ------------------------------------------------------------
def smoke_runs(tmp_path, seeds, experiment, epochs=1):
    spec = sweep.SweepSpec(methods=["mp1"], seeds=seeds, tasks=["metaworld-drawer-close"], profile="smoke",
                           overrides={"train": {"epochs": epochs}, "eval": {"episodes": 1}}, results=tmp_path / "runs",
                           experiment=experiment)
    return spec, sweep.plan(spec)


def check_done(runs):
    for r in runs:
        status = rundir.read_status(r.dir)
        assert status["state"] == "done", status
        assert [e["epoch"] for e in store.read_jsonl(r.dir / "eval.jsonl")] == [0, 1]
        assert json.loads((r.dir / "environment.json").read_text())["torch_threads"] == 1


@pytest.mark.slow
def test_smoke_sweep_through_submitit_local_executor(tmp_path, smoke_dataset):
    spec, runs = smoke_runs(tmp_path, [0, 1], "submitit")
    exe = executors.make("slurm", workers=2, folder=tmp_path / "submitit", cluster="local", gpus=0)
    summary = launcher.execute(runs, spec, exe)
    assert summary.ok and summary.count("done") == 2, summary
    check_done(runs)
    again = launcher.execute(runs, spec, executors.make("slurm", folder=tmp_path / "submitit", cluster="local", gpus=0))
    assert again.skipped == 2 and not again.states


@pytest.mark.slow
def test_smoke_sweep_through_ray_on_a_local_instance(tmp_path, smoke_dataset):
    pytest.importorskip("ray")
    spec, runs = smoke_runs(tmp_path, [0], "ray")
    with tempfile.TemporaryDirectory(prefix="rt", dir="/tmp") as temp:  # Ray's socket paths must be short
        exe = executors.RayExecutor(workers=2, temp_dir=temp)
        try:
            assert exe.ray.cluster_resources()["CPU"] == 2 and exe.workers == 2
            summary = launcher.execute(runs, spec, exe)
        finally:
            exe.close()
        assert not exe.ray.is_initialized()
    assert summary.ok and summary.count("done") == 1, summary
    check_done(runs)


def test_slurm_and_ray_clients_missing_or_unreachable_are_one_line_errors(tmp_path, monkeypatch):
    pytest.importorskip("submitit")
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch, squeue, scontrol here
    with pytest.raises(UserError, match=r"--executor slurm needs the Slurm client \(sbatch, squeue, scontrol not "
                                        r"on PATH\)"):
        executors.make("slurm", folder=tmp_path, gpus=0)
    executors.make("slurm", folder=tmp_path, cluster="local", gpus=0)  # the local trial path needs no client
    pytest.importorskip("ray")
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.time()
    with pytest.raises(UserError, match=rf"--ray-address 127.0.0.1:{port}: no Ray cluster reachable there"):
        executors.make("ray", address=f"127.0.0.1:{port}")
    assert time.time() - t0 < 60  # a wide margin, under load too: not ray.init's minutes of retries


def test_extra_sbatch_options_and_the_signal_before_a_time_limit():
    assert executors.parse_slurm_options(["account=lab", "--qos=high", "constraint=a100&nvlink"]) == \
        {"account": "lab", "qos": "high", "constraint": "a100&nvlink"}
    for bad in ("account", "=x", "qos="):
        with pytest.raises(UserError, match=rf"--slurm-option '{bad}' is not KEY=VALUE"):
            executors.parse_slurm_options([bad])
    # Slurm checks limits every 30 s: the warning must come well after a short job starts
    assert [executors.slurm_signal_delay_s(m) for m in (2, 5, 6, 60, 24 * 60)] == [30, 75, 90, 90, 90]
    with pytest.raises(UserError, match="--time must be at least 1, not 0"):
        executors.make("slurm", time_min=0)


def test_more_than_one_gpu_per_run_is_refused_on_every_executor():
    """Fails on the code before the rule: --gpus 2 was accepted, and each run used one of its two GPUs."""
    for name in executors.NAMES:
        with pytest.raises(UserError, match=r"^--gpus 2: a run trains on one GPU; allowed: 0 or 1"):
            executors.check(name, gpus=2)
    executors.check("local", gpus=1)


def test_slurm_mem_from_the_budget_reaches_submitit_and_is_refused_elsewhere(tmp_path):
    """--mem (default: core.budget's estimate of a resume's host memory, which the CLI passes) becomes submitit's
    mem_gb, i.e. sbatch's --mem; on another executor it is a one-line error."""
    pytest.importorskip("submitit")
    exe = executors.make("slurm", folder=tmp_path, cluster="local", gpus=0, mem_gb=7)
    assert exe.executor._executor.parameters["mem_gb"] == 7  # sbatch --mem=7GB on Slurm
    for name, bad in (("local", 4), ("slurm", 0)):
        with pytest.raises(UserError, match="--mem"):
            executors.check(name, mem_gb=bad)
