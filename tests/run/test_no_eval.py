"""Data without a simulator (docs/data.md): numpy arrays -> a zarr dataset (the converter) -> `train --no-eval`
and `run --datasets ... --no-eval` through the real CLI, at the smoke size -> checkpoints, an export that
load_policy rebuilds with the data's own sizes, and tables and status that say "not evaluated", never 0%."""
import pytest
import torch

from omp_bench.core import rundir, store
from omp_bench.core.errors import UserError
from omp_bench.data import convert
from omp_bench.model.policy import load_policy
from omp_bench.run import keep

pytestmark = pytest.mark.slow

SMOKE = ["--profile", "smoke", "--set", "eval.episodes=1"]  # eval.episodes: set, and never used
# the arm's run: 3 epochs checkpointed every 2; its whole latest.pt kept, for a resumed run to be compared with
ARM_TRAIN = {"train.epochs": 3, "train.checkpoint_every": 2, "train.keep_resume_state": "true"}


@pytest.fixture(scope="module")
def robots(tmp_path_factory, robot_arrays):
    """Two robots' recordings converted from numpy: a 7-D arm with xyz clouds, a 2-D gripper with xyz+rgb."""
    root = tmp_path_factory.mktemp("robots")
    convert.from_numpy(root / "arm.zarr", **robot_arrays(action=7, state=5))
    convert.from_numpy(root / "gripper.zarr", **robot_arrays(rows=(12, 9, 15), action=2, state=3, channels=6, seed=1))
    return root


@pytest.fixture(scope="module")
def commands(robots, cli):
    """The module's two commands, started together (the machine's second core would wait otherwise):
    `train --dataset arm.zarr --no-eval` with no --task (ARM_TRAIN), in the default folder;
    `run --datasets arm.zarr,gripper.zarr --no-eval`, one smoke run of each through the sweep."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(2)
    train = pool.submit(cli, "train", "--method", "omp-dde", "--dataset", robots / "arm.zarr", "--no-eval", *SMOKE,
                        *(f"--set={k}={v}" for k, v in ARM_TRAIN.items()), "--quiet", cwd=robots, timeout=300)
    sweep = pool.submit(cli, "run", "--datasets", f"{robots / 'arm.zarr'},{robots / 'gripper.zarr'}", "--no-eval",
                        "--methods", "omp-dde", "--seeds", "0", *SMOKE, "--results", robots / "sweep", cwd=robots,
                        timeout=300)
    yield {"train": train, "sweep": sweep}
    pool.shutdown(cancel_futures=True)


def finished(future) -> str:
    res = future.result()
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


@pytest.fixture(scope="module")
def trained(robots, commands):
    return robots / "results" / "runs" / "single" / "omp-dde" / "arm" / "seed0", finished(commands["train"])


def test_train_without_evaluation_takes_the_datas_sizes_checkpoints_and_exports(trained, robot_arrays):
    run_dir, out = trained
    assert "not evaluated" in " ".join(out.split())
    status = rundir.read_status(run_dir)
    assert (status["state"], status["epoch"], status["evaluated"], status["last_success"]) == ("done", 3, False,
                                                                                               None)
    cfg = rundir.read_config(run_dir)
    assert (cfg.task, cfg.eval.enabled, cfg.train.checkpoint_every) == ("arm", False, 2)
    assert rundir.evaluations(run_dir) == []
    assert [r["step"] for r in store.read_jsonl(rundir.train_log(run_dir))] == [5, 10, 15]  # 3 epochs of 5
    # no score: the top k are the latest checkpoints (epoch 2, and the last), best is the last: the export
    assert sorted(rundir.top_checkpoints(run_dir)) == [2, 3]
    best = torch.load(rundir.checkpoint_file(run_dir, "best"), weights_only=True)
    assert (best["epoch"], best["success_rate"], best[keep.POLICY_FILE]) == (3, None, keep.export_reference())
    epoch2 = torch.load(rundir.top_checkpoints(run_dir)[2], weights_only=True)
    assert epoch2["success_rate"] is None and "norm.action.scale" in epoch2["policy"]
    assert "optimizer" in torch.load(rundir.checkpoint_file(run_dir, "last"), weights_only=True)  # kept (ARM_TRAIN)

    policy = load_policy(rundir.export_dir(run_dir))
    assert (policy.action_dim, policy.norm["agent_pos"].scale.shape[0]) == (7, 5)
    arrays = robot_arrays(action=7, state=5)
    obs = {"point_cloud": torch.from_numpy(arrays["point_cloud"][None, :2, :, :3]).float(),
           "agent_pos": torch.from_numpy(arrays["state"][None, :2]).float()}
    action = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))["action"]
    assert action.shape == (1, 3, 7) and torch.isfinite(action).all()  # n_action_steps of the smoke profile


def test_a_run_without_a_simulator_is_refused_by_reeval_in_one_line(trained):
    from omp_bench.run.reeval import reevaluate

    with pytest.raises(UserError, match="trained on dataset .*arm.zarr without a simulator .*task 'arm' is a label"):
        reevaluate(trained[0], episodes=2)


@pytest.fixture(scope="module")
def swept(robots, commands):
    return robots / "sweep", finished(commands["sweep"])


def test_a_sweep_over_two_datasets_trains_each_with_its_own_sizes(swept):
    results, out = swept
    text = " ".join(out.split())
    assert "2 done, 0 failed" in text and "done omp-dde/arm/seed0 (not evaluated)" in text and "0%" not in text
    for label, sizes in (("arm", (7, 5)), ("gripper", (2, 3))):
        run_dir = results / "datasets-smoke" / "omp-dde" / label / "seed0"
        assert rundir.read_status(run_dir)["state"] == "done"
        policy = load_policy(rundir.export_dir(run_dir))
        assert (policy.action_dim, policy.norm["agent_pos"].scale.shape[0]) == sizes
    ledger = rundir.read_ledger(results / "datasets-smoke")
    assert sorted(e["task"] for e in ledger["runs"].values()) == ["arm", "gripper"]


def test_tables_and_status_say_not_evaluated_instead_of_zero(swept):
    from rich.console import Console

    from omp_bench.report import stats, tables
    from omp_bench.sweep import progress

    results, _ = swept
    per_task = tables.per_task_table(results, experiment="datasets-smoke")
    assert "| arm | not evaluated |" in per_task and "| gripper | not evaluated |" in per_task
    main = tables.make_table(results, experiment="datasets-smoke")
    head, row = main.splitlines()[0], main.splitlines()[2]
    assert head.endswith("| arm | gripper | Average |")  # each dataset a column, outside the paper's Average
    assert row.endswith("| not evaluated | not evaluated | - |") and "0.0" not in row  # no cell reads 0%
    assert "2 runs were not evaluated (eval.enabled false: arm, gripper) and count in no mean" in main
    with pytest.raises(UserError, match="every one was trained without evaluation"):
        stats.report(tables.collect(results, "datasets-smoke"))
    from omp_bench.report import site

    index = site.build(results, "datasets-smoke", results / "site")  # the results site says so too
    assert index.read_text().count("not evaluated") >= 4  # the table's two cells, the runs list's two scores
    page = (index.parent / "runs" / "omp-dde__arm__seed0.html").read_text()
    assert "not evaluated (<code>eval.enabled</code> false)" in page and "% over" not in page
    console = Console(record=True, width=200)
    console.print(progress.render(progress.collect(results), show_all=True))
    rows = [line for line in console.export_text().splitlines() if "seed0" in line]
    assert len(rows) == 2 and all(line.count("not evaluated") == 2 and "%" not in line for line in rows)


class Stop(BaseException):
    """A kill, as the run sees it (not an Exception, which the run records as `failed`)."""


def test_a_run_without_evaluation_stopped_between_checkpoints_resumes_from_the_last(robots, trained, tmp_path,
                                                                                    same_training):
    """Killed after epoch 3's training, before its checkpoint (the last was epoch 2's): the rerun resumes there
    and ends as the uninterrupted run (`train`'s, the same config) did, bit for bit, with the same checkpoints."""
    from omp_bench.core.config import parse_set, resolve
    from omp_bench.run import train

    reference = trained[0]
    overrides = parse_set(["eval.enabled=false", "eval.episodes=1", f"data.dataset={robots / 'arm.zarr'}",
                           *(f"{k}={v}" for k, v in ARM_TRAIN.items())])
    cfg = resolve("omp-dde", "arm", 0, "smoke", overrides)
    assert cfg.config_hash() == rundir.config_hash_of(reference)
    run = tmp_path / "run"

    def stop(kind, **kw):
        if kind == "epoch" and kw["epoch"] == 3:
            raise Stop

    with pytest.raises(Stop):
        train.train_run(cfg, run, show_progress=False, on_event=stop)
    assert rundir.read_status(run)["checkpoint_epoch"] == 2 and sorted(rundir.top_checkpoints(run)) == [2]
    assert train.train_run(cfg, run, show_progress=False)["state"] == "done"
    same_training(run, reference)
    assert sorted(rundir.top_checkpoints(run)) == sorted(rundir.top_checkpoints(reference)) == [2, 3]
