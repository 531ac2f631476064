"""Before and at a Slurm submission, without a cluster: the GPU preflight reads `sinfo -o %G`, and a refused sbatch
leaves its runs `unsubmitted`. The Slurm commands here are small executables on PATH that print what a real one
prints (sinfo's gres lists, sbatch's refusal on stderr with exit 1): the parse and the bookkeeping are real, the
cluster is not. tests/cluster runs the same paths against the one-node Slurm (`make test-cluster`)."""
import os
import re
import stat

import pytest

from omp_bench.core import rundir
from omp_bench.core.errors import UserError
from omp_bench.sweep import executors, launcher, progress
from omp_bench.sweep import sweeper as sweep

GRES_REFUSAL = "sbatch: error: Invalid generic resource (gres) specification"


def slurm_on_path(tmp_path, monkeypatch, sinfo: str | None = "debug*|(null)", sbatch_error: str = GRES_REFUSAL):
    """sinfo printing `sinfo` for `-h -o %P|%G` (None: a sinfo that cannot reach a controller), an sbatch that
    refuses every job with `sbatch_error`, and the squeue / scontrol / srun the executor looks for."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    scripts = {
        "sinfo": (f"printf '%s\\n' {' '.join(repr(ln) for ln in sinfo.splitlines())}" if sinfo is not None else
                  "echo 'sinfo: error: Unable to contact slurm controller (connect failure)' >&2; exit 1"),
        "sbatch": f"echo {sbatch_error!r} >&2; exit 1",
        "squeue": "exit 0",
        "scontrol": "exit 0",
        "srun": "exit 0",  # submitit's SlurmExecutor refuses to start where no srun is on PATH (a fresh machine)
    }
    for name, body in scripts.items():
        path = bin_dir / name
        path.write_text(f"#!/bin/sh\n{body}\n")
        path.chmod(path.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")


def test_a_gpu_request_no_partition_offers_is_refused_with_the_fix(tmp_path, monkeypatch):
    """Fails on the code before the preflight: nothing asked sinfo, and sbatch refused the array later."""
    slurm_on_path(tmp_path, monkeypatch, sinfo="debug*|(null)")
    with pytest.raises(UserError) as refused:
        executors.require_gpus_offered(1, None, defaulted=True)
    assert str(refused.value) == ("--gpus 1 (the default): partition debug (the default) offers no GPUs (sinfo -o "
                                  "%G: (null)); --gpus 0 for CPU nodes")
    executors.require_gpus_offered(0, None)  # CPU runs ask for nothing
    executors.require_gpus_offered(1, "nosuch")  # a partition Slurm does not know: sbatch's own error names it

    slurm_on_path(tmp_path, monkeypatch, sinfo="cpu*|(null)\ngpu|gpu:a100:4(S:0-1),mps:100\ngpu|gpu:2")
    with pytest.raises(UserError, match=r"^--gpus 1: partition cpu \(the default\) offers no GPUs .*; --gpus 0 for "
                                        r"CPU nodes, or --partition gpu for GPU nodes$"):
        executors.require_gpus_offered(1, None)
    executors.require_gpus_offered(1, "gpu")
    executors.require_gpus_offered(1, "cpu,gpu")  # sbatch takes a list: one with GPUs is enough
    with pytest.raises(UserError, match=r"partition cpu offers no GPUs \(sinfo -o %G: \(null\)\)"):
        executors.require_gpus_offered(1, "cpu")

    slurm_on_path(tmp_path, monkeypatch, sinfo="shared*|mps:100,license:4")  # MPS shares are not GPUs
    with pytest.raises(UserError, match="offers no GPUs"):
        executors.require_gpus_offered(1, None)
    slurm_on_path(tmp_path, monkeypatch, sinfo=None)  # no controller to ask: sbatch will say
    executors.require_gpus_offered(1, None)


def test_the_gpu_preflight_refuses_a_sweep_in_one_line_before_anything_is_written(tmp_path, monkeypatch, cli):
    """The command a new user types on a CPU-only cluster: no --gpus, so one GPU per run."""
    pytest.importorskip("submitit")
    slurm_on_path(tmp_path, monkeypatch, sinfo="debug*|(null)")
    res = cli("run", "--tasks", "metaworld-drawer-close", "--methods", "mp1", "--seeds", "0,1", "--profile", "smoke",
              "--results", str(tmp_path / "runs"), "--executor", "slurm", "--no-wait")
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.strip().splitlines() == ["error: --gpus 1 (the default): partition debug (the default) offers "
                                               "no GPUs (sinfo -o %G: (null)); --gpus 0 for CPU nodes"], res.stderr
    assert not (tmp_path / "runs").exists()


def test_a_refused_submission_leaves_its_runs_unsubmitted_with_the_reason(tmp_path, monkeypatch, capsys,
                                                                         smoke_dataset):
    """Fails on the code before: the refused runs had no status, and `status` counted them as queued."""
    pytest.importorskip("submitit")
    slurm_on_path(tmp_path, monkeypatch)
    spec = sweep.SweepSpec(methods=["mp1"], seeds=[0, 1], tasks=["metaworld-drawer-close"], profile="smoke",
                           overrides={"train": {"epochs": 1}}, results=tmp_path / "runs", experiment="refused")
    runs = sweep.plan(spec)
    rundir.write_config(runs[1].dir, runs[1].hash, runs[1].cfg.to_dict())
    rundir.write_status(runs[1].dir, state="stopped", epoch=3, epochs=1)  # an earlier attempt, to be resumed
    exe = executors.make("slurm", folder=tmp_path / "submitit", gpus=0)
    with pytest.raises(UserError, match=rf"^sbatch refused the job array of 2 runs: {re.escape(GRES_REFUSAL)} .*; 2 runs left "
                                        rf"unsubmitted \(the same command submits them again\)$"):
        launcher.execute(runs, spec, exe, wait=False)
    assert capsys.readouterr().err == ""  # sbatch's lines only in the one error (submitit printed them too)
    for r in runs:
        status = rundir.read_status(r.dir)
        assert status["state"] == "unsubmitted" and GRES_REFUSAL in status["error"], status
        assert sweep.action_of(r)[0] == "run"  # the same command submits it again
    assert rundir.read_status(runs[1].dir)["epoch"] == 3  # what the run had done stays recorded

    states = progress.collect(tmp_path / "runs", "refused")["refused"]
    assert [s.state for s in states] == ["unsubmitted", "unsubmitted"]
    counts = progress.counts(states)
    assert counts["queued"] == 0 and counts["unsubmitted"] == 2

    launcher.submitting([r.dir for r in runs])  # what a retry does just before it submits them
    assert [rundir.read_status(r.dir).get("state") for r in runs] == ["queued", "queued"]
    assert rundir.read_status(runs[0].dir).get("error") is None


def test_a_refused_run_that_a_worker_holds_keeps_the_workers_status(tmp_path):
    """A rerun refused while an earlier submission's job still writes a run: that run's status is the worker's."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    rundir.write_status(run_dir, state="running", epoch=2)
    lock = rundir.try_lock(run_dir)  # the worker's
    try:
        launcher.record_unsubmitted([run_dir], "sbatch refused")
    finally:
        lock.close()
    assert rundir.read_status(run_dir)["state"] == "running"
    launcher.record_unsubmitted([run_dir], "sbatch refused")  # once it has ended, the refusal is recorded
    assert rundir.read_status(run_dir)["state"] == "unsubmitted"
