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


@pytest.mark.timeout(1800)  # a minute or two idle; the deadlines below leave a loaded machine the time it needs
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

    wait_until(lambda: not in_queue(array), 1200, "the array to leave the queue", every=2)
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


# about 4 minutes on an idle 2-core machine; each attempt gets less done under load: 22 minutes with
# a parallel `make test` at load 15 (2026-12-17; 13 requeues by epoch 213 of 240)
@pytest.mark.timeout(3600)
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
                   (status_of(requeued).get("epoch") or 0) >= 4, 900, "the run to pass epoch 4")
        t0 = time.time()
        subprocess.run(["scontrol", "requeue", job_of(requeued)], check=True)
        wait_until(lambda: (status_of(requeued).get("restarts") or 0) >= 1 and
                   status_of(requeued).get("state") == "running", 600, "the run to start again after the requeue")
        back_after = time.time() - t0
        for exp, sweep in sweeps.items():
            assert sweep.wait(timeout=3300) == 0, (tmp_path / f"{exp}.log").read_text()  # it ends with its run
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


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    """The exit-2 refusal of a command: its one line on stderr (no traceback)."""
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_a_gpu_request_no_partition_offers_is_refused_before_anything_is_written(tmp_path, slurm):
    """The one-node cluster has no GPUs: a sweep that asks one per run (the default) is refused in one line with
    the fix, before a folder is written or anything is submitted. Before: sbatch refused the array ("Invalid
    generic resource (gres) specification") after every run folder had been written, and `status` then showed the
    runs as queued."""
    args = sweep_args(tmp_path / "runs", "gpu", "0,1", "--set", "train.epochs=1", "--no-wait")
    at = args.index("--gpus")
    del args[at:at + 2]  # the default: one GPU per run
    line = one_line_error(omp_bench(*args, check=False))
    assert "--gpus 1 (the default): partition debug (the default) offers no GPUs" in line, line
    assert "--gpus 0 for CPU nodes" in line, line
    assert not (tmp_path / "runs").exists()
    line = one_line_error(omp_bench(*args, "--gpus", 1, "--partition", slurm, check=False))
    assert line.endswith(f"--gpus 1: partition {slurm} offers no GPUs (sinfo -o %G: (null)); --gpus 0 for CPU "
                         f"nodes"), line


def test_a_submission_sbatch_refuses_leaves_its_runs_unsubmitted_and_the_same_command_submits_them(tmp_path,
                                                                                                    slurm):
    """sbatch refuses the array (a partition the cluster does not have yet): one line, exit 2, and both runs say
    `unsubmitted` with sbatch's reason, in status.json and in `omp-bench status`. Once the partition exists, the
    same command submits them. Before: the runs had no status and `status` showed them as queued."""
    results = tmp_path / "runs"
    partition = "later"
    args = sweep_args(results, "refused", "0,1", "--set", "train.epochs=1", "--partition", partition,
                      "--slurm-option", "begin=now+1hour",  # submitted, the jobs wait: nothing needs to run
                      "--no-wait")
    line = one_line_error(omp_bench(*args, check=False))
    assert line.startswith("error: sbatch refused the job array of 2 runs:"), line
    assert "invalid partition" in line.lower() and "2 runs left unsubmitted" in line, line
    dirs = [run_dir(results, "refused", k) for k in range(2)]
    assert [status_of(d).get("state") for d in dirs] == ["unsubmitted"] * 2, [status_of(d) for d in dirs]
    assert all("invalid partition" in status_of(d)["error"].lower() for d in dirs)
    seen = omp_bench("status", "--results", results, "--experiment", "refused").stdout
    flat = "".join(ch for ch in seen if ch not in "│ \n")  # the table wraps long cells over several lines
    assert all(f"seed{k}unsubmitted" in flat for k in range(2)), seen
    assert flat.count("sbatchrefusedthejobarrayof2runs") == 2, seen

    subprocess.run(["scontrol", "create", f"PartitionName={partition}", "Nodes=ALL", "State=UP"], check=True)
    array = None
    try:
        out = omp_bench(*args).stdout
        assert "2 to run" in out and "submitted 2 jobs" in out, out
        jobs = [job_of(d) for d in dirs]
        array = jobs[0].split("_")[0]
        assert f"Partition={partition}" in scontrol(array), scontrol(array)
        assert [status_of(d).get("state") for d in dirs] == ["queued"] * 2, [status_of(d) for d in dirs]
        assert all(status_of(d).get("error") is None for d in dirs)
        seen = omp_bench("status", "--results", results, "--experiment", "refused", "--all").stdout
        flat = "".join(ch for ch in seen if ch not in "│ \n")
        assert "unsubmitted" not in seen and all(f"seed{k}queued" in flat for k in range(2)), seen
        assert all(f"{job}PENDING" in flat for job in jobs), seen
    finally:
        if array is not None:
            subprocess.run(["scancel", array], check=False)
            wait_until(lambda: not in_queue(array), 300, "the cancelled array to leave the queue")
        subprocess.run(["scontrol", "delete", f"PartitionName={partition}"], check=False)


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
