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
    `train --dataset arm.zarr --no-eval` with no --task, 3 epochs checkpointed every 2, in the default folder;
    `run --datasets arm.zarr,gripper.zarr --no-eval`, one smoke run of each through the sweep."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(2)
    train = pool.submit(cli, "train", "--method", "omp-dde", "--dataset", robots / "arm.zarr", "--no-eval", *SMOKE,
                        "--set", "train.epochs=3", "--set", "train.checkpoint_every=2", "--quiet", cwd=robots,
                        timeout=300)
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
    assert keep.is_finished(run_dir)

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
    assert "2 done, 0 failed" in text and "best not evaluated" in text and "0%" not in text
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
    console = Console(record=True, width=200)
    console.print(progress.render(progress.collect(results), show_all=True))
    rows = [line for line in console.export_text().splitlines() if "seed0" in line]
    assert len(rows) == 2 and all(line.count("not evaluated") == 2 and "%" not in line for line in rows)
