"""The NaN guard on a real smoke sweep: a run whose loss goes non-finite (a learning rate of 1e6) stops cleanly as
`failed` with its step and loss terms, keeps its last good checkpoint, shows in `omp-bench status`, and the sweep
goes on with its other run."""
import re
import subprocess
import sys

import pytest
import torch

from omp_bench.core import rundir

pytestmark = pytest.mark.slow


def cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "omp_bench.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_a_non_finite_step_fails_its_run_keeps_its_checkpoint_and_the_sweep_goes_on(tmp_path, smoke_dataset):
    grid = tmp_path / "lr.yaml"
    grid.write_text("variants:\n  ok: {}\n  huge-lr: {train: {lr: 1.0e+6}}\n")
    results = tmp_path / "runs"
    res = cli("run", "--tasks", "metaworld-drawer-close", "--methods", "mp1", "--seeds", "0", "--profile", "smoke",
              "--grid", str(grid), "--set", "train.epochs=1", "--set", "eval.episodes=1", "--results", str(results),
              "--experiment", "nan")
    assert res.returncode == 1, res.stdout + res.stderr  # one run failed: the sweep says so, after finishing
    runs = results / "nan" / "mp1"
    assert rundir.read_status(runs / "ok" / "metaworld-drawer-close" / "seed0")["state"] == "done"

    bad = runs / "huge-lr" / "metaworld-drawer-close" / "seed0"
    status = rundir.read_status(bad)
    assert status["state"] == "failed"
    error = status["error"]
    assert re.match(r"NonFiniteStep: non-finite (loss|gradient.*) at step \d+: .*loss_mse=nan", error), error
    assert "the last good checkpoint (epoch 0) is kept" in error, error
    ck = torch.load(rundir.checkpoint_file(bad, "last"), map_location="cpu", weights_only=True)
    assert ck["epoch"] == 0
    assert all(torch.isfinite(v).all() for v in ck["policy"].values() if v.is_floating_point())
    assert not rundir.export_dir(bad).exists()  # a failed run exports nothing

    shown = cli("status", "--results", str(results), "--experiment", "nan", "--all", timeout=120)
    said = " ".join(shown.stdout.split())
    assert "failed" in said and "NonFiniteStep" in said, shown.stdout


def test_train_stops_at_a_non_finite_step_with_one_line_and_exit_code_2(tmp_path, smoke_dataset):
    run_dir = tmp_path / "run"
    res = cli("train", "--method", "mp1", "--task", "metaworld-drawer-close", "--profile", "smoke", "--quiet",
              "--set", "train.lr=1e6", "--set", "train.epochs=1", "--set", "eval.episodes=1", "--out", str(run_dir))
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    message = " ".join(res.stderr.split())
    assert re.search(r"error: non-finite (loss|gradient.*) at step \d+: .*loss=nan; the last good checkpoint "
                     r"\(epoch 0\) is kept", message), message
    assert rundir.read_status(run_dir)["state"] == "failed"
    assert rundir.checkpoint_file(run_dir, "last").exists()
