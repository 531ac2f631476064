"""`omp-bench run --executor slurm` against a real one-node Slurm: arrays, failures, --no-wait and status,
time limits and requeues. Smoke profile, tiny budgets: the file takes a few minutes on 2 cores."""
import json
import subprocess
from pathlib import Path

import pytest

from conftest import eval_epochs, omp_bench, status_of, wait_until

TASK = "metaworld-drawer-close"


def sweep_args(results, experiment, seeds, *extra):
    return ["run", "--tasks", TASK, "--methods", "mp1", "--seeds", seeds, "--profile", "smoke",
            "--set", "eval.episodes=1", "--results", results, "--experiment", experiment,
            "--executor", "slurm", "--gpus", 0, "--cpus", 1, *extra]


def run_dir(results, experiment, seed) -> Path:
    return Path(results) / experiment / "mp1" / TASK / f"seed{seed}"


def job_of(d: Path) -> str:
    return json.loads((d / "scheduler.json").read_text())["job_id"]


def scontrol(job: str) -> str:
    return subprocess.run(["scontrol", "show", "job", "-o", job], capture_output=True, text=True).stdout


def in_queue(job: str) -> bool:
    out = subprocess.run(["squeue", "-h", "-r", "-j", job.split("_")[0]], capture_output=True, text=True).stdout
    return bool(out.strip())


def test_array_with_a_failing_run_no_wait_status_and_rerun(tmp_path, slurm):
    results = tmp_path / "runs"
    broken = run_dir(results, "arr", 2)
    (broken / "checkpoints").mkdir(parents=True)
    (broken / "checkpoints" / "latest.pt").write_bytes(b"not a checkpoint")  # this run fails when it resumes
    args = sweep_args(results, "arr", "0,1,2", "--set", "train.epochs=1", "--workers", 2, "--time", 5,
                      "--partition", slurm, "--slurm-option", "comment=omp-bench-test")
    out = omp_bench(*args, "--no-wait").stdout
    assert "submitted 3 jobs" in out and "datasets: 1 needed" in out, out
    dirs = [run_dir(results, "arr", k) for k in range(3)]
    jobs = [job_of(d) for d in dirs]
    array = jobs[0].split("_")[0]
    assert {j.split("_")[0] for j in jobs} == {array}  # one job array
    info = scontrol(array)
    assert "ArrayTaskThrottle=2" in info and "Comment=omp-bench-test" in info, info  # parallelism, extra option
    seen = omp_bench("status", "--results", results, "--experiment", "arr", "--all").stdout
    assert "slurm job" in seen and array in seen and ("PENDING" in seen or "RUNNING" in seen), seen

    wait_until(lambda: not in_queue(array), 300, "the array to leave the queue", every=2)
    assert [status_of(d)["state"] for d in dirs] == ["done", "done", "failed"]
    assert [eval_epochs(d) for d in dirs[:2]] == [[0, 1], [0, 1]]
    assert all(status_of(d)["slurm_job"] == j for d, j in zip(dirs, jobs))
    seen = omp_bench("status", "--results", results, "--experiment", "arr").stdout
    log = json.loads((broken / "scheduler.json").read_text())["stdout"]
    flat = "".join(ch for ch in seen if ch not in "│ \n")  # the table wraps a long path over several lines
    assert "corruptcheckpoint" in flat and f"(log:{log})" in flat, seen
    assert "corrupt checkpoint" in Path(log).read_text()
    progress = Path(job_log(dirs[0])).read_text()  # plain progress lines in the Slurm log: no terminal there
    assert "mp1 metaworld-drawer-close seed 0: eval at epoch 1/1: success" in progress, progress

    again = omp_bench(*args, check=False)  # the done runs are skipped, the failed one is retried (and fails)
    assert again.returncode == 1, again.stdout + again.stderr
    assert "2 done (skipped)" in again.stdout and "0 done, 1 failed" in again.stdout, again.stdout
    assert "corrupt checkpoint" in again.stdout
    assert [eval_epochs(d) for d in dirs[:2]] == [[0, 1], [0, 1]]  # untouched


def job_log(d: Path) -> str:
    return json.loads((d / "scheduler.json").read_text())["stdout"]


def start_sweep(args, log_path: Path) -> subprocess.Popen:
    import os
    import sys

    return subprocess.Popen([sys.executable, "-m", "omp_bench.cli", *map(str, args)], stdout=open(log_path, "w"),
                            stderr=subprocess.STDOUT, env=dict(os.environ, COLUMNS="200"))


@pytest.mark.timeout(1800)  # about 4 minutes on an idle 2-core machine; each attempt gets less done under load
def test_time_limit_and_scontrol_requeue_resume_with_every_evaluation_once(tmp_path, slurm, same_training):
    """Two sweeps at once. "limit": one run with a 2-minute limit and more work than fits in one attempt; submitit
    signals it before the limit, it checkpoints and requeues itself (maybe more than once). "requeue": one run
    requeued from outside (`scontrol requeue`, as a preemption does), which kills it. Both resume from their
    checkpoints and end with each evaluation exactly once; the killed one ends as its config trained without a
    stop does (the time-limited one's 240 epochs are not trained twice here)."""
    import time

    results = tmp_path / "runs"
    # experiment: epochs, eval_every, --time. "limit" must outlast one attempt on an idle machine too: its USR2
    # comes 60-90 s into a 2-minute job, and 80 smoke epochs took 45 s there (done before any signal), 240 take ~2 min
    plans = {"limit": (240, 40, 2), "requeue": (20, 10, 5)}
    sweeps = {}
    try:
        for exp, (epochs, every, limit) in plans.items():
            args = sweep_args(results, exp, "0", "--set", f"train.epochs={epochs}", "--set",
                              f"train.eval_every={every}", "--set", "train.checkpoint_every=2",
                              "--set", "train.keep_resume_state=true", "--time", limit)  # latest.pt kept whole
            sweeps[exp] = start_sweep(args, tmp_path / f"{exp}.log")
        timed, requeued = run_dir(results, "limit", 0), run_dir(results, "requeue", 0)
        wait_until(lambda: status_of(requeued).get("state") == "running" and
                   (status_of(requeued).get("epoch") or 0) >= 4, 300, "the run to pass epoch 4")
        t0 = time.time()
        subprocess.run(["scontrol", "requeue", job_of(requeued)], check=True)
        wait_until(lambda: (status_of(requeued).get("restarts") or 0) >= 1 and
                   status_of(requeued).get("state") == "running", 120, "the run to start again after the requeue")
        back_after = time.time() - t0
        for exp, sweep in sweeps.items():
            assert sweep.wait(timeout=1500) == 0, (tmp_path / f"{exp}.log").read_text()
    finally:
        for sweep in sweeps.values():
            if sweep.poll() is None:
                sweep.kill()
    for exp, d in (("limit", timed), ("requeue", requeued)):
        epochs, every, _ = plans[exp]
        assert "1 done, 0 failed" in (tmp_path / f"{exp}.log").read_text()
        assert status_of(d)["state"] == "done" and status_of(d)["restarts"] >= 1, status_of(d)
        assert eval_epochs(d) == list(range(0, epochs + 1, every)), d  # each evaluation exactly once
        assert "resuming at epoch" in Path(job_log(d)).read_text()
    assert "Caught signal SIGUSR2" in Path(job_log(timed)).read_text()  # the time limit's warning, not a kill
    from omp_bench.core import rundir
    from omp_bench.run.train import train_run

    train_run(rundir.read_config(requeued), tmp_path / "uninterrupted", show_progress=False)
    same_training(requeued, tmp_path / "uninterrupted")  # bit for bit: a CPU step is deterministic
    print(f"requeued run running again after {back_after:.0f} s; restarts: {status_of(timed)['restarts']} "
          f"(time limit), {status_of(requeued)['restarts']} (scontrol requeue)")


def test_a_partition_slurm_refuses_is_a_one_line_error(tmp_path, slurm):
    bad = omp_bench(*sweep_args(tmp_path / "runs", "bad", "0", "--set", "train.epochs=1", "--partition", "nosuch"),
                    check=False)
    assert bad.returncode == 2, bad.stdout + bad.stderr
    assert "error: sbatch refused the job array of 1 runs:" in bad.stderr and "Traceback" not in bad.stderr
    assert "invalid partition" in bad.stderr.lower(), bad.stderr


def test_a_plugin_method_from_the_working_directory_trains_in_a_slurm_job(tmp_path, slurm, smoke_dataset):
    """A method named module:Class, found only in the sweep's working directory (the console script does not put
    it on sys.path; omp-bench does, and exports it in PYTHONPATH), is imported again inside the Slurm job, which
    starts there with the sweep's environment."""
    import sys

    plugin_dir = Path(__file__).parents[1] / "methods" / "plugin"
    results = tmp_path / "runs"
    args = ["run", "--tasks", TASK, "--methods", "omp_toy_flow:ToyFlow", "--seeds", 0, "--profile", "smoke",
            "--set", "train.epochs=1", "--set", "eval.episodes=1", "--set", f"data.dataset={smoke_dataset}",
            "--set", "env.episode_length=10", "--results", results, "--experiment", "plugin",
            "--executor", "slurm", "--gpus", 0, "--cpus", 1, "--time", 5, "--partition", slurm]
    res = subprocess.run([str(Path(sys.executable).parent / "omp-bench"), *map(str, args)], capture_output=True,
                         text=True, timeout=600, cwd=plugin_dir)
    assert res.returncode == 0, res.stdout + res.stderr
    done = results / "plugin" / "omp_toy_flow:ToyFlow" / TASK / "seed0"
    assert status_of(done)["state"] == "done" and status_of(done)["nfe"] == 2 and "slurm_job" in status_of(done)
    assert eval_epochs(done) == [0, 1]
