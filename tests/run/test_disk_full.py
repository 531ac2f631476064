"""A full disk, on a real tmpfs of a few MB as the run folder: one line naming the file and the space it needed,
exit 2, the run `failed` with that error, only whole files left (no temporary, no torn line), and the same command
resumes to the end once the filesystem is made larger (every evaluation once). A sweep goes on with its other runs
and reports the one that failed. (Cost: three smoke runs, about 25 s of CPU.)

A smoke run writes, at each evaluation, top/epoch<e>.pt (1.7 MB, the EMA policy in float16; best.pt is a hard link
to it) and latest.pt (13.4 MB: policy, EMA, Adam's moments, written beside the previous one): 22 MiB (23 MB) has
room for its first evaluation's files (15 MB), not for the second's (30 MB with the old latest.pt still there).
"""
import json
import subprocess
import sys

import pytest
import torch

from omp_bench.core import rundir, store

pytestmark = pytest.mark.slow

EPOCHS = 1


def smoke_settings(dataset) -> list[str]:
    return ["--profile", "smoke", "--set", f"train.epochs={EPOCHS}", "--set", "eval.episodes=1", "--set",
            "env.episode_length=10", "--set", f"data.dataset={dataset}"]


def omp_bench(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "omp_bench.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=600)


def assert_only_whole_files(folder) -> None:
    """No temporary file left, every checkpoint loads, every log line and state file parses."""
    files = [p for p in folder.rglob("*") if p.is_file()]
    assert not [p for p in files if p.name.endswith(".tmp")], files
    for p in files:
        if p.suffix == ".pt":
            torch.load(p, map_location="cpu", weights_only=True)
        elif p.suffix == ".jsonl":
            [json.loads(line) for line in p.read_text().splitlines()]  # strict: a torn line raises
        elif p.suffix == ".json":
            json.loads(p.read_text())


def epochs_logged(run_dir) -> list[int]:
    return [r["epoch"] for r in store.read_jsonl(run_dir / "eval.jsonl")]


def test_train_on_a_full_disk_fails_in_one_line_and_resumes_once_there_is_space(tmpfs, tmp_path, smoke_dataset):
    run_dir = tmpfs(tmp_path / "disk", 22) / "run"  # room for epoch 0's checkpoints, not for epoch 1's
    command = ["train", "--method", "omp-dde", "--task", "metaworld-drawer-close", *smoke_settings(smoke_dataset),
               "--quiet", "--out", run_dir]
    result = omp_bench(*command)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    message = result.stderr.strip().splitlines()[-1]  # one line (after train.device auto's note of its choice)
    assert f"error: no space left on device to write {run_dir}/checkpoints/" in message, message
    assert "MB, " in message and "free there; once there is space the same command resumes from epoch 0" in message
    status = rundir.read_status(run_dir)
    assert status["state"] == "failed" and status["error"].startswith("DiskFull: no space left on device"), status
    assert_only_whole_files(run_dir)
    assert epochs_logged(run_dir) in ([0], [0, 1])  # epoch 1's line, if written, is dropped on resume

    tmpfs(tmp_path / "disk", 64)
    result = omp_bench(*command)
    assert result.returncode == 0, result.stderr
    assert rundir.read_status(run_dir)["state"] == "done"
    assert epochs_logged(run_dir) == list(range(EPOCHS + 1))  # every evaluation once
    assert_only_whole_files(run_dir)


def test_a_sweep_goes_on_when_one_runs_disk_is_full_and_reports_it(tmpfs, tmp_path, smoke_dataset):
    """Seed 0's folder is a tmpfs too small for its second checkpoint; seed 1's is on the ordinary disk."""
    results = tmp_path / "results"
    full, other = (results / "full" / "omp-dde" / "metaworld-drawer-close" / f"seed{s}" for s in (0, 1))
    tmpfs(full, 22)  # an empty folder: a new run to the sweep
    command = ["run", "--tasks", "metaworld-drawer-close", "--methods", "omp-dde", "--seeds", "0,1",
               *smoke_settings(smoke_dataset), "--workers", "1", "--experiment", "full", "--results", results]
    result = omp_bench(*command)
    assert result.returncode == 1, result.stdout + result.stderr
    status = rundir.read_status(full)
    assert status["state"] == "failed" and status["error"].startswith("DiskFull: no space left on device"), status
    assert rundir.read_status(other)["state"] == "done"  # started after seed 0 failed
    out = " ".join(result.stdout.split())
    assert "1 done, 1 failed" in out and f"no space left on device to write {full}/checkpoints/" in out, out
    assert_only_whole_files(full)
    assert epochs_logged(other) == list(range(EPOCHS + 1))
    # its resumption once there is space is train_run's, as above: a rerun of the sweep resumes a failed run
