"""--logger tensorboard|wandb: the trackers hold what train.jsonl and eval.jsonl hold, and a resumed run continues
the same wandb run with steps that neither repeat nor go back.

One tiny smoke run (2 epochs of 3 steps, a line per step) with both loggers, stopped at step 5 (its checkpoint:
epoch 1, step 3) and resumed by `omp-bench train`, as a user does after Ctrl-C; the resume drops train.jsonl's
steps 4 and 5 and retrains them, and records a rollout video at its last evaluation (eval.video_episodes is not
hashed). The wandb offline runs are read back with wandb's own reader (`wandb leet inspect --json`, the records of
a .wandb file), the TensorBoard events with TensorBoard's EventAccumulator.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from omp_bench.core import config, rundir, store
from omp_bench.core.errors import UserError
from omp_bench.run import loggers, stopping, train

pytestmark = pytest.mark.slow  # tensorboard and wandb are dev extras: these tests run wherever the suite does

SETTINGS = ["train.epochs=2", "train.steps_per_epoch=3", "train.log_every=1", "eval.episodes=1",
            "env.episode_length=12"]
STOP_AT_STEP = 5  # after the checkpoint of epoch 1 (step 3): the resume retrains steps 4 and 5
BOTH = ["tensorboard", "wandb"]


def run_config(dataset):
    return config.resolve("omp-dde", "metaworld-drawer-close", 0, "smoke",
                          config.deep_update(config.parse_set(SETTINGS), {"data": {"dataset": str(dataset)}}))


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory, smoke_dataset):
    """The run stopped at step 5 in this process, then resumed to the end by the CLI; read-only."""
    run_dir = tmp_path_factory.mktemp("logged") / "run"
    with loggers.opened(BOTH, run_dir) as log:
        def stop_at_step(kind, **kw):
            log(kind, **kw)
            if kind == "train" and kw["record"]["step"] == STOP_AT_STEP:
                raise stopping.Stopped("SIGTERM")  # what the signal handler raises

        with pytest.raises(stopping.Stopped):
            train.train_run(run_config(smoke_dataset), run_dir, show_progress=False, on_event=stop_at_step)
    first = store.read_json_or_empty(rundir.logger_state_file(run_dir, "wandb"))
    sets = [arg for s in SETTINGS for arg in ("--set", s)]
    res = subprocess.run([sys.executable, "-m", "omp_bench.cli", "train", "--method", "omp-dde", "--task",
                          "metaworld-drawer-close", "--profile", "smoke", "--dataset", str(smoke_dataset), *sets,
                          "--set", "eval.video_episodes=1",
                          "--out", str(run_dir), "--quiet", "--logger", "tensorboard", "--logger", "wandb"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "wandb: offline run" in res.stderr
    return run_dir, first


@pytest.fixture(scope="module")
def attempts(resumed_run):
    """The resumed run's wandb records, per offline run (one per start)."""
    return wandb_attempts(resumed_run[0])


def wandb_records(offline_run) -> list[dict]:
    """Every record of an offline run's .wandb file, as wandb's own reader prints them."""
    out = subprocess.run([sys.executable, "-m", "wandb", "leet", "inspect", "--json", str(offline_run)],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def wandb_attempts(run_dir) -> list[list[dict]]:
    """The records of each offline run in the run folder, in the order they started."""
    attempts = [wandb_records(d) for d in rundir.wandb_dir(run_dir).glob("offline-run-*")]
    return sorted(attempts, key=lambda records: next(r["run"]["start_time"] for r in records if r["type"] == "run"))


def tensorboard_scalars(run_dir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(rundir.tensorboard_dir(run_dir)))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_both_trackers_hold_the_losses_and_successes_of_train_jsonl(resumed_run, attempts):
    run_dir, _ = resumed_run
    lines, evals = store.read_jsonl(rundir.train_log(run_dir)), store.read_jsonl(rundir.eval_log(run_dir))
    assert [r["step"] for r in lines] == list(range(1, 7)) and [r["epoch"] for r in evals] == [0, 1, 2]
    history = [r["history"]["item"] for attempt in attempts for r in attempt if r["type"] == "history"]
    for key in ("loss", "grad_norm", "lr"):
        logged = [(h["_step"], h[f"train/{key}"]) for h in history if f"train/{key}" in h]
        assert logged == [(r["step"], r[key]) for r in lines], key  # every step once, the same float
    assert [(h["_step"], h["eval/success_rate"]) for h in history if "eval/success_rate" in h] == \
        [(r["step"], r["success_rate"]) for r in evals]
    scalars = tensorboard_scalars(run_dir)
    assert [s for s, _ in scalars["train/loss"]] == [r["step"] for r in lines]
    np.testing.assert_array_equal([v for _, v in scalars["train/loss"]],  # TensorBoard keeps float32
                                  np.float32([r["loss"] for r in lines]))
    assert scalars["eval/success_rate"] == [(r["step"], r["success_rate"]) for r in evals]


def test_a_resumed_run_continues_the_wandb_run_with_steps_that_only_go_forward(resumed_run, attempts):
    run_dir, first = resumed_run
    state = store.read_json_or_empty(rundir.logger_state_file(run_dir, "wandb"))
    assert state["id"] == first["id"] and (first["step"], state["step"]) == (STOP_AT_STEP, 6)
    assert len(attempts) == 2
    for records in attempts:
        run = next(r["run"] for r in records if r["type"] == "run")
        assert run["run_id"] == state["id"] and run["project"] == "omp-bench"
        assert run["config"]["update"]["method"] == "omp-dde"  # the resolved config ...
        assert run["config"]["update"]["environment"]["versions"]["torch"]  # ... and the software stack
    steps = [[r["history"]["item"]["_step"] for r in records if r["type"] == "history"] for records in attempts]
    assert steps[0][-1] == STOP_AT_STEP and steps[1][0] == STOP_AT_STEP + 1  # 4 and 5 not sent again
    flat = [s for attempt in steps for s in attempt]
    assert flat == sorted(set(flat))
    assert len(list(rundir.tensorboard_dir(run_dir).glob("events.out.tfevents.*"))) == 2  # one file per start


def test_the_rollout_video_reaches_both_trackers(resumed_run, attempts):
    run_dir, _ = resumed_run
    [last] = [r for r in store.read_jsonl(rundir.eval_log(run_dir)) if r.get("videos")]
    [item] = [r["history"]["item"] for r in attempts[1] if r["type"] == "history" and "eval/video0._type" in
              r["history"]["item"]]
    assert item["_step"] == last["step"] and item["eval/video0._type"] == "video-file"
    [copied] = rundir.wandb_dir(run_dir).glob(f"offline-run-*/files/{item['eval/video0.path']}")
    assert copied.read_bytes() == Path(last["videos"][0]).read_bytes()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(rundir.tensorboard_dir(run_dir)), size_guidance={"images": 0})
    events.Reload()
    assert [e.step for e in events.Images("eval/video0")] == [last["step"]]  # add_video: an animated image


def test_a_logger_sends_the_lines_an_earlier_attempt_wrote_without_sending(tmp_path):
    """An attempt killed between writing its lines and sending them (or a logger first named on a resumed run):
    at the next start the logger sends what the files hold beyond what it sent, in step order, and nothing twice."""
    for step in (1, 2, 3, 4):
        store.append_jsonl(rundir.train_log(tmp_path), {"step": step, "epoch": 0, "loss": 1.0 / step})
    store.append_jsonl(rundir.eval_log(tmp_path), {"epoch": 1, "step": 4, "time": 0.0, "success_rate": 0.5})
    store.atomic_write_json(rundir.logger_state_file(tmp_path, "tensorboard"), {"step": 2, "epoch": 0})
    with loggers.opened(["tensorboard"], tmp_path) as log:
        log("start", config={}, environment={}, step=4)
        log("train", record={"step": 4, "epoch": 0, "loss": 9.0})  # sent already: dropped
        log("train", record={"step": 5, "epoch": 1, "loss": 0.2})
    scalars = tensorboard_scalars(tmp_path)
    assert scalars["train/loss"] == [(3, np.float32(1 / 3)), (4, 0.25), (5, np.float32(0.2))]
    assert scalars["eval/success_rate"] == [(4, 0.5)] and "train/step" not in scalars and "eval/time" not in scalars
    assert store.read_json_or_empty(rundir.logger_state_file(tmp_path, "tensorboard")) == {"step": 5, "epoch": 1}


def test_a_run_folder_of_another_config_gets_no_tracker_files(tmp_path, smoke_dataset):
    """train_run refuses the folder (it holds another config); the loggers opened before must leave it as it was."""
    run_dir = tmp_path / "run"
    rundir.write_config(run_dir, "0" * 16, {"method": "another"})
    before = sorted(p.name for p in run_dir.iterdir())
    with loggers.opened(BOTH, run_dir) as log:
        with pytest.raises(UserError, match="holds a different config"):
            train.train_run(run_config(smoke_dataset), run_dir, show_progress=False, on_event=log)
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_an_unknown_logger_or_a_missing_package_is_one_line_before_anything_is_written(tmp_path, cli):
    res = cli("train", "--method", "omp-dde", "--task", "metaworld-reach", "--profile", "smoke",
              "--out", tmp_path / "run", "--logger", "mlflow")
    assert res.returncode == 2 and "unknown logger 'mlflow'; allowed: tensorboard, wandb" in res.stderr
    code = ("import sys; sys.modules['wandb'] = None; from omp_bench.cli import main; "
            f"sys.argv = ['omp-bench', 'train', '--method', 'omp-dde', '--task', 'metaworld-reach', "
            f"'--out', {str(tmp_path / 'run')!r}, '--logger', 'wandb']; main()")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "pip install 'omp-bench[wandb]'" in res.stderr, res.stderr
    assert not (tmp_path / "run").exists()


def test_wandb_stays_offline_unless_the_user_says_otherwise(monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    assert loggers.wandb_mode() == "offline"
    monkeypatch.setenv("WANDB_MODE", "online")
    assert loggers.wandb_mode() == "online"
