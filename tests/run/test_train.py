import pytest

from omp_bench.core import rundir, store
from omp_bench.run import train
from omp_bench.core.config import resolve

pytestmark = pytest.mark.slow


class Stop(BaseException):
    """A kill, as the run sees it: not an error (an Exception is recorded as `failed`), like the worker's Stopped."""


def test_run_stopped_after_first_evaluation_resumes_without_repeating_or_losing(tmp_path, smoke_dataset):
    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", {"train": {"epochs": 3}})
    run_dir = tmp_path / "run"

    def stop_after_first_eval(kind, **kw):
        if kind == "eval" and kw["epoch"] == 1:
            raise Stop

    with pytest.raises(Stop):
        train.train_run(cfg, run_dir, show_progress=False, on_event=stop_after_first_eval)
    evals = store.read_jsonl(run_dir / "eval.jsonl")
    assert [r["epoch"] for r in evals] == [0, 1]
    assert rundir.read_status(run_dir)["state"] == "running"

    resumed = []
    status = train.train_run(cfg, run_dir, show_progress=False, on_event=lambda kind, **kw: resumed.append((kind, kw)))
    assert ("resume", {"epoch": 1}) in resumed
    evals = store.read_jsonl(run_dir / "eval.jsonl")
    assert [r["epoch"] for r in evals] == [0, 1, 2, 3]
    assert [r["step"] for r in evals] == [0, 5, 10, 15]  # training continued from its step count
    assert status["state"] == "done" and status["nfe"] == 1  # recorded for the tables (OMP-DDE: one step)
    assert all(len(r["seeds"]) == r["episodes"] == 2 for r in evals)
    # fresh seeds (the smoke profile keeps the paper's default): new at every evaluation, recorded, replayable
    from omp_bench.run.evaluate import evaluation_seeds

    assert all(r["seed_protocol"] == "fresh" and r["seeds"] == evaluation_seeds(cfg, r["epoch"])[0] for r in evals)
    assert len({tuple(r["seeds"]) for r in evals}) == len(evals)
    precision = store.read_json_or_empty(run_dir / "environment.json")["precision"]
    assert precision["matmul"] == "ieee" and precision["autocast"] is None  # CPU float32, no train.amp
    assert (run_dir / "checkpoints" / "best.pt").exists() and (run_dir / "export" / "model.safetensors").exists()


def test_a_line_written_after_the_last_checkpoint_is_dropped_on_resume(tmp_path, smoke_dataset):
    """A kill between the evaluation line and its checkpoint must not leave a duplicate."""
    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", {"train": {"epochs": 2}})
    run_dir = tmp_path / "run"

    def stop(kind, **kw):
        if kind == "eval" and kw["epoch"] == 1:
            raise Stop

    with pytest.raises(Stop):
        train.train_run(cfg, run_dir, show_progress=False, on_event=stop)
    store.append_jsonl(run_dir / "eval.jsonl", {"epoch": 2, "step": 10, "success_rate": 0.0})  # orphan line
    train.train_run(cfg, run_dir, show_progress=False)
    assert [r["epoch"] for r in store.read_jsonl(run_dir / "eval.jsonl")] == [0, 1, 2]


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    from omp_bench.core.errors import UserError

    bad = tmp_path / "latest.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="corrupt checkpoint"):
        train.load_checkpoint(bad)


@pytest.mark.parametrize("args, needle", [
    (["train", "--method", "omp-xyz", "--task", "metaworld-reach"], "unknown method 'omp-xyz'"),
    (["train", "--method", "omp-dde", "--task", "metaworld-nope"], "unknown task 'metaworld-nope'"),
    (["train", "--method", "omp-dde", "--task", "metaworld-reach", "--set", "train.epochz=3"], "epochz"),
    (["train", "--method", "omp-dde", "--task", "metaworld-reach", "--set", "train.epochs"], "malformed --set"),
    (["train", "--method", "omp-dde", "--task", "metaworld-reach", "--set", "objective.lambda_daa=1"],
     "lambda_daa"),
    (["train", "--method", "omp-dde", "--task", "metaworld-reach", "--profile", "fast"], "unknown profile 'fast'"),
    (["train", "--method", "mp1", "--task", "metaworld-reach", "--set", "objective.adaptive_gamma=0.5"],
     "objective.adaptive_gamma was renamed objective.adaptive_p"),
    (["train", "--method", "omp-dde", "--task", "metaworld-reach", "--dataset", "/nonexistent.zarr"],
     "missing dataset"),
])
def test_bad_input_is_one_line_exit_2(cli, tmp_path, args, needle):
    res = cli(*args, "--out", str(tmp_path / "run"))
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip()
    assert needle in err and "Traceback" not in err
    assert len(err.splitlines()) == 1, err
