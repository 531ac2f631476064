import json
import os
import sys
import tempfile
import time
from pathlib import Path

import pytest

from omp_bench.sweep import executors
from omp_bench.core import rundir, store
from omp_bench.sweep import launcher
from omp_bench.sweep import sweeper as sweep
from omp_bench.core.errors import UserError


def drain(exe, timeout=60):
    """Poll an executor until every submitted run ended; returns {run_dir: exit code}."""
    codes, deadline = {}, time.time() + timeout
    while time.time() < deadline:
        codes.update(exe.poll())
        if not exe.active() and not getattr(exe, "queue", None) and not getattr(exe, "jobs", None):
            return codes
        time.sleep(0.1)
    pytest.fail(f"runs still active after {timeout} s: {exe.active()}")


def write_env(run_dir: Path) -> list[str]:
    """A tiny real worker: records the environment the pool gave it (instead of training)."""
    code = ("import json, os, sys, time; time.sleep(0.3); json.dump({k: os.environ.get(k) for k in "
            "('CUDA_VISIBLE_DEVICES', 'MUJOCO_EGL_DEVICE_ID', 'OMP_NUM_THREADS')}, open(sys.argv[1] + '/env.json', "
            "'w'))")
    return [sys.executable, "-c", code, str(run_dir)]


def test_local_pool_gives_each_slot_its_own_gpu_and_one_thread(tmp_path):
    dirs = [tmp_path / f"r{i}" for i in range(4)]
    for d in dirs:
        d.mkdir()
    exe = executors.LocalExecutor(workers=2, gpus=["3", "5"], command=write_env)
    exe.submit(dirs)
    exe.poll()
    assert len(exe.active()) == 2  # never more than `workers` at once
    codes = drain(exe)
    assert codes == {d: 0 for d in dirs}
    envs = [json.loads((d / "env.json").read_text()) for d in dirs]
    assert {e["CUDA_VISIBLE_DEVICES"] for e in envs} == {"3", "5"}
    assert all(e["MUJOCO_EGL_DEVICE_ID"] == e["CUDA_VISIBLE_DEVICES"] and e["OMP_NUM_THREADS"] == "1" for e in envs)
    cpu = executors.LocalExecutor(gpus=[], command=write_env)
    assert cpu.workers == 1  # no GPU: one slot unless --workers says otherwise
    cpu.submit([dirs[0]])
    drain(cpu)
    assert json.loads((dirs[0] / "env.json").read_text())["CUDA_VISIBLE_DEVICES"] == \
        os.environ.get("CUDA_VISIBLE_DEVICES")  # left as it was
    assert executors.LocalExecutor(gpus=["0", "1", "2"]).workers == 3  # one slot per GPU by default


def test_local_stop_ends_running_workers_and_drops_the_queue(tmp_path):
    dirs = [tmp_path / f"r{i}" for i in range(3)]
    for d in dirs:
        d.mkdir()
    exe = executors.LocalExecutor(workers=2, gpus=[], command=lambda d: [sys.executable, "-c",
                                                                          "import time; time.sleep(60)"])
    exe.submit(dirs)
    exe.poll()
    t0 = time.time()
    exe.stop()
    assert time.time() - t0 < 10  # SIGINT, not the 30 s grace and a kill
    assert not exe.active() and not exe.queue and exe.poll() == []
    assert not (dirs[2] / "worker.log").exists()  # the queued run never started


@pytest.mark.parametrize("name, module", [("slurm", "submitit"), ("ray", "ray")])
def test_missing_optional_backend_is_a_clear_error(tmp_path, monkeypatch, name, module):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    with pytest.raises(UserError, match=rf"--executor {name} needs the {module} package: pip install "
                                        rf"'omp-bench\[{name}\]'"):
        executors.make(name, folder=tmp_path)


def test_unknown_executor_and_bad_workers_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="unknown executor 'kubernetes'; allowed: local, ray, slurm"):
        executors.make("kubernetes")
    with pytest.raises(UserError, match="--workers must be at least 1, not 0"):
        executors.make("local", workers=0)


# -- the same smoke sweep through submitit and Ray ------------------------------------------------------------
def smoke_runs(tmp_path, seeds, experiment):
    spec = sweep.SweepSpec(methods=["mp1"], seeds=seeds, tasks=["metaworld-drawer-close"], profile="smoke",
                           overrides={"train": {"epochs": 1}, "eval": {"episodes": 1}}, results=tmp_path / "runs",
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
    assert time.time() - t0 < 10  # not ray.init's minutes of retries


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
