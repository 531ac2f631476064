import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from omp_bench.sweep import executors
from omp_bench.core import config
from omp_bench.sweep import progress
from omp_bench.core import rundir, store
from omp_bench.sweep import sweeper as sweep
from omp_bench.core.errors import UserError


def spec(tmp_path, **kw):
    base = dict(methods=["omp-dde", "mp1"], seeds=[0, 10], tasks=["metaworld-drawer-close"], profile="smoke",
                results=tmp_path / "runs", experiment="exp")
    base.update(kw)
    return sweep.SweepSpec(**base)


# -- planning -------------------------------------------------------------------------------------------------
def test_plan_crosses_methods_tasks_seeds_and_grid_variants_into_run_folders(tmp_path):
    s = spec(tmp_path, methods=["omp-jvp", "omp-dde"], seeds=[0, 10, 20], tasks=None, suite="metaworld-hard",
             grid="loss", experiment=None)
    runs = sweep.plan(s)
    tasks = ["metaworld-assembly", "metaworld-hand-insert", "metaworld-pick-place", "metaworld-push"]
    assert len(runs) == 2 * 4 * 4 * 3
    assert s.experiment_name() == "metaworld-hard-loss-smoke"
    assert {r.task for r in runs} == set(tasks) and {r.seed for r in runs} == {0, 10, 20}
    assert {r.variant for r in runs} == {"full", "no-da", "no-disp", "no-da-no-disp"}
    r = next(r for r in runs if (r.method, r.variant, r.task, r.seed) == ("omp-dde", "no-da", "metaworld-push", 10))
    assert r.dir == tmp_path / "runs" / "metaworld-hard-loss-smoke" / "omp-dde" / "no-da" / "metaworld-push" / "seed10"
    assert r.cfg.objective["lambda_da"] == 0 and r.cfg.objective["lambda_disp"] == 0.5
    assert r.cfg.objective["derivative"] == "dde" and r.cfg.profile == "smoke"
    full = next(x for x in runs if (x.method, x.variant, x.task, x.seed) == ("omp-dde", "full", "metaworld-push", 10))
    assert full.cfg.objective["lambda_da"] == 1.0
    assert len({x.hash for x in runs}) == len(runs)  # every run is a distinct config
    assert len({x.dir for x in runs}) == len(runs)


def test_planned_configs_are_exactly_what_config_resolve_gives(tmp_path):
    """The plan resolves once per method / variant / family and copies task and seed in: check it against a
    direct config.resolve for runs of both families, with --set and a grid."""
    s = spec(tmp_path, methods=["mp1", "omp-jvp"], seeds=[0, 20], tasks=None, suite="paper", grid="horizon",
             overrides={"train": {"epochs": 7}, "objective": {"lambda_disp": 0.25}})
    runs = sweep.plan(s)
    grid = sweep.load_grid("horizon")
    picked = [r for r in runs if r.task in ("adroit-pen", "metaworld-reach", "metaworld-stick-pull")][::5]
    assert {r.task.split("-")[0] for r in picked} == {"adroit", "metaworld"} and len(picked) >= 4
    for r in picked:
        expected = config.resolve(r.method, r.task, r.seed, "smoke",
                                  config.deep_update(s.overrides, grid.variants[r.variant]))
        assert r.cfg.to_dict() == expected.to_dict()
        assert r.hash == expected.config_hash() == r.cfg.config_hash()
        assert r.epochs == expected.epochs
    long = next(r for r in runs if r.variant == "long")
    assert (long.cfg.horizon.horizon, long.cfg.horizon.n_action_steps, long.cfg.horizon.n_obs_steps) == (16, 8, 2)


def test_grids_shipped_with_the_project():
    assert sweep.available_grids() == ["dde-tangent", "epsilon", "horizon", "lambda-da", "loss"]
    eps = sweep.load_grid("epsilon")
    assert [v["objective"]["epsilon"] for v in eps.variants.values()] == [0.005, 0.01, 0.001, 0.0005, 0.0001]
    assert eps.methods == ["omp-dde"]
    horizon = sweep.load_grid("horizon")
    assert {k: (v["horizon"]["horizon"], v["horizon"]["n_action_steps"]) for k, v in horizon.variants.items()} == \
        {"short": (4, 3), "medium": (8, 4), "long": (16, 8)}
    lam = sweep.load_grid("lambda-da")  # the two choices the paper leaves open (issue 11, item 10)
    assert [v["objective"]["lambda_da"] for v in lam.variants.values()] == [0.1, 0.5, 1.0, 2.0]
    assert lam.methods == ["omp-jvp", "omp-dde"]
    tangent = sweep.load_grid("dde-tangent")
    assert [v["objective"]["dde_tangent"] for v in tangent.variants.values()] == ["v_hat", "v"]
    assert tangent.methods == ["omp-dde"]


@pytest.mark.parametrize("kw, needle", [
    ({"grid": "losses"}, "unknown grid 'losses'; allowed: dde-tangent, epsilon, horizon, lambda-da, loss"),
    ({"grid": "epsilon"}, "grid 'epsilon' does not apply to method 'mp1'"),
    ({"grid": "loss", "methods": ["omp-dde"], "overrides": {"objective": {"lambda_da": 0.5}}},
     "--set objective.lambda_da clashes with grid 'loss'"),
    ({"methods": ["omp-xyz"]}, "unknown method 'omp-xyz'"),
    ({"tasks": ["metaworld-nope"]}, "unknown task 'metaworld-nope'"),
    ({"tasks": None, "suite": "metaworld-hardest"}, "unknown suite 'metaworld-hardest'"),
    ({"tasks": ["metaworld-reach"], "suite": "metaworld-hard"}, "'metaworld-reach' is not in suite 'metaworld-hard'"),
    ({"seeds": []}, "at least one seed"),
    ({"experiment": "../elsewhere"}, "not a plain folder name"),
    ({"overrides": {"train": {"epochz": 1}}}, "epochz"),
    # datasets without a simulator (docs/data.md)
    ({"tasks": None, "datasets": ["robot.zarr"]}, "--datasets needs --no-eval"),
    ({"datasets": ["robot.zarr"], "evaluate": False}, "give --datasets or --suite/--tasks, not both"),
    ({"tasks": None, "datasets": ["robot.zarr", "other/robot.zarr"], "evaluate": False},
     "datasets robot.zarr and other/robot.zarr would both be task 'robot'"),
    ({"tasks": None, "datasets": ["my robot.zarr"], "evaluate": False}, "task label 'my robot' of dataset"),
])
def test_bad_sweeps_are_user_errors(tmp_path, kw, needle):
    with pytest.raises(UserError) as err:
        sweep.plan(spec(tmp_path, **kw))
    assert needle in str(err.value)


def test_bad_grid_files_are_user_errors(tmp_path):
    (tmp_path / "g1.yaml").write_text("variants: {-L_DA: {objective: {lambda_da: 0}}}\n")
    (tmp_path / "g2.yaml").write_text("variant: {a: {}}\n")
    (tmp_path / "g3.yaml").write_text("variants: {a: 3}\n")
    for name, needle in (("g1", "not a plain folder name"), ("g2", "unknown key"), ("g3", "must map to config")):
        with pytest.raises(UserError, match=needle):
            sweep.load_grid(str(tmp_path / f"{name}.yaml"))


def test_dry_run_of_the_full_paper_sweep_is_cheap(cli, tmp_path):
    """37 tasks x 6 methods x 3 seeds planned without torch or a simulator (what it costs: `bench dry-run`)."""
    args = ["run", "--suite", "paper", "--methods", "all", "--seeds", "0,10,20", "--dry-run", "--results",
            str(tmp_path / "runs")]
    first = cli(*args)  # the first plan after a code change resolves (imports torch) and memoises
    assert first.returncode == 0, first.stderr
    res = cli(*args)
    assert res.returncode == 0, res.stderr
    said = " ".join(res.stdout.split())
    assert "666 runs" in said and "666 to run" in said, said[-500:]
    assert "metaworld-plate-slide-back-side" in res.stdout and "adroit-hammer" in res.stdout
    # the disk and memory budget (core/budget.py): the paper network's numbers
    assert "disk per run (the largest, 255.4 M parameters): at the end 2.55 GB" in said, said[-800:]
    assert "disk for the sweep: 1.43 TB at the end" in said and "a resume reads 4.09 GB (latest.pt)" in said
    assert not (tmp_path / "runs").exists()  # a dry run writes nothing
    probe = subprocess.run([sys.executable, "-c", (
        "import sys; from omp_bench.sweep import sweeper as sweep; "
        "r = sweep.plan(sweep.SweepSpec(methods=['omp-jvp','omp-dde','mp1','flowpolicy','dp3','simple-dp3'], "
        "seeds=[0, 10, 20], suite='paper')); "
        "print(len(r), 'torch' in sys.modules, 'metaworld' in sys.modules, 'mujoco' in sys.modules)")],
        capture_output=True, text=True, timeout=60)
    assert probe.stdout.split() == ["666", "False", "False", "False"], probe.stderr


# -- what a sweep does with existing folders ------------------------------------------------------------------
def test_actions_skip_done_resume_unfinished_refuse_another_config(tmp_path):
    runs = sweep.plan(spec(tmp_path))
    assert [sweep.action_of(r)[0] for r in runs] == ["run"] * 4
    for r in runs:
        sweep.write_config(r)
    rundir.write_status(runs[0].dir, state="done")
    (runs[1].dir / "checkpoints").mkdir()
    (runs[1].dir / "checkpoints" / "latest.pt").write_bytes(b"")
    rundir.write_status(runs[1].dir, state="failed", error="boom")
    assert [sweep.action_of(r)[0] for r in runs] == ["skip", "resume", "run", "run"]
    other = sweep.plan(spec(tmp_path, overrides={"train": {"epochs": 3}}))
    action, message = sweep.action_of(other[0])
    assert action == "conflict"
    assert str(other[0].dir) in message and runs[0].hash in message and other[0].hash in message


def test_written_config_is_the_one_train_reads_and_accepts(tmp_path):
    from omp_bench.run import train

    run = sweep.plan(spec(tmp_path))[0]
    sweep.write_config(run)
    assert rundir.read_config(run.dir).config_hash() == run.hash
    train.prepare_run_dir(run.cfg, run.dir)  # the worker's check: same config, no error


def test_status_lists_planned_runs_and_refuses_unknown_experiments(cli, tmp_path):
    runs = sweep.plan(spec(tmp_path))
    s = spec(tmp_path)
    sweep.write_ledger(tmp_path / "runs" / "exp", runs, {runs[3].rel: "holds a different config"}, s)
    for r in runs[:3]:
        sweep.write_config(r)
    rundir.write_status(runs[0].dir, state="done", epoch=2, epochs=2, best_success=0.5)
    started = time.time() - 10
    rundir.write_status(runs[1].dir, state="running", epoch=1, epochs=2, pid=os.getpid(), host=socket.gethostname(),
                       started=started, start_epoch=0, last_success=0.25)
    rundir.write_status(runs[2].dir, state="running", epoch=1, epochs=2, pid=2 ** 22 + 12345,  # no such process
                       host=socket.gethostname())
    states = {s.rel: s for s in progress.collect(tmp_path / "runs")["exp"]}
    assert [states[r.rel].state for r in runs] == ["done", "running", "stopped", "conflict"]
    # 1 epoch in 10 s, read at a given time (no wall clock in the assert: a loaded machine cannot flake it)
    assert progress.read_state(runs[1].dir, runs[1].rel, now=started + 10).rate == pytest.approx(0.1)
    # left: 1 epoch of the running run, 1 of the stopped one, at the running run's rate; the conflict is not waited for
    assert progress.eta_seconds(list(states.values())) == pytest.approx(2 / states[runs[1].rel].rate)
    res = cli("status", "--results", str(tmp_path / "runs"), "--experiment", "exp")
    assert res.returncode == 0, res.stderr
    assert runs[1].rel in res.stdout and "25%" in res.stdout and "holds a different config" in res.stdout
    bad = cli("status", "--results", str(tmp_path / "runs"), "--experiment", "nope")
    assert bad.returncode == 2 and "unknown experiment 'nope'" in bad.stderr and "exp" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_live_view_redraws_in_a_terminal_and_prints_lines_in_a_log(tmp_path):
    import io

    from rich.console import Console

    runs = sweep.plan(spec(tmp_path))
    for r in runs:
        sweep.write_config(r)
    rundir.write_status(runs[0].dir, state="done", epoch=2, epochs=2, best_success=1.0)
    rundir.write_status(runs[1].dir, state="failed", error="boom")  # retried by this sweep: shown as queued
    todo = runs[1:]
    out = io.StringIO()
    live = progress.LiveProgress("exp", Console(file=out, force_terminal=True, width=150))
    live.on_sweep_start(runs, todo, {})
    assert [s.state for s in live.snapshot()] == ["done", "queued", "queued", "queued"]
    rundir.write_status(runs[1].dir, state="running", epoch=1, epochs=2, last_success=0.5, error=None)
    live.on_poll({runs[1].dir}, [])
    live.on_sweep_end()
    text = out.getvalue()
    assert runs[1].rel in text and "1/2" in text and "50%" in text and "running" in text
    log = io.StringIO()
    live = progress.LiveProgress("exp", Console(file=log, force_terminal=False))
    live.on_sweep_start(runs, todo, {})
    rundir.write_status(runs[1].dir, state="done", epoch=2, epochs=2, best_success=0.5)
    live.on_poll(set(), [runs[1].dir])
    live.on_sweep_end()
    assert log.getvalue().strip() == f"[1/3] done {runs[1].rel} (best 50%)"


def test_tensorboard_without_the_package_is_a_clear_error(tmp_path):
    """The CLI in an interpreter where tensorboard cannot be imported (None in sys.modules is Python's own "not
    importable": find_spec says None, import raises), so the test runs where the dev extras installed it."""
    args = ["run", "--tasks", "metaworld-reach", "--methods", "mp1", "--seeds", "0", "--profile", "smoke",
            "--results", str(tmp_path), "--tensorboard"]
    code = ("import sys; sys.modules['tensorboard'] = None; from omp_bench.cli import main; "
            f"sys.argv = ['omp-bench', *{args!r}]; main()")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "pip install 'omp-bench[tensorboard]'" in res.stderr, res.stderr
    assert not list(tmp_path.rglob("status.json"))


# -- real sweeps ----------------------------------------------------------------------------------------------
# two epochs, evaluated at 0 and 2, with a checkpoint after epoch 1 too: a run killed after it resumes trained state;
# finished runs keep their whole latest.pt, to compare the resumed run's with an uninterrupted one's
SMOKE = ["--tasks", "metaworld-drawer-close,metaworld-door-close", "--methods", "omp-dde,mp1", "--seeds", "0,1",
         "--profile", "smoke", "--set", "train.epochs=2", "--set", "train.eval_every=2",
         "--set", "train.checkpoint_every=1", "--set", "train.keep_resume_state=true", "--set", "eval.episodes=1",
         "--workers", "2", "--experiment", "smoke"]


def start(*args):
    # default SIGINT in the sweep even when the test runner itself was started in the background (SIGINT ignored)
    return subprocess.Popen([sys.executable, "-m", "omp_bench.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=executors.default_stop_signals)


def statuses(exp: Path) -> dict[str, dict]:
    return {p.parent.relative_to(exp).as_posix(): json.loads(p.read_text()) for p in exp.rglob("status.json")}


def wait_for(pred, proc, timeout):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = pred()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"the sweep ended early (rc {proc.returncode}):\n{proc.stdout.read()}")
        time.sleep(0.3)
    proc.kill()
    pytest.fail("timed out waiting")


def epochs_of(run_dir: Path) -> list[int]:
    return [r["epoch"] for r in store.read_jsonl(run_dir / "eval.jsonl")]


@pytest.mark.slow
def test_smoke_sweep_stopped_and_killed_then_rerun_does_only_the_missing_work(cli, tmp_path, smoke_dataset,
                                                                            same_training):
    results = tmp_path / "runs"
    exp = results / "smoke"
    args = ["run", *SMOKE, "--results", str(results)]

    # 1. Ctrl-C of the sweep (SIGINT to the parent only) while runs are in flight
    proc = start(*args)
    wait_for(lambda: sum(s.get("state") == "done" for s in statuses(exp).values()) >= 2 and
             any(s.get("state") == "running" for s in statuses(exp).values()), proc, 150)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=90)
    assert proc.returncode == 130, out
    after_stop = statuses(exp)
    assert "running" not in {s["state"] for s in after_stop.values()}, after_stop
    assert "stopped" in {s["state"] for s in after_stop.values()}, after_stop
    done_first = {rel for rel, s in after_stop.items() if s["state"] == "done"}
    logs_first = {rel: (exp / rel / "eval.jsonl").read_bytes() for rel in done_first}

    # 2. rerun, and kill -9 one worker after its epoch-1 checkpoint (trained weights, EMA, AdamW and sampler state
    # to restore: the epoch-0 one holds the initial state, which a resume that restored nothing rebuilds): the sweep
    # records it and carries on
    proc = start(*args)

    def a_checkpointed_running_run():
        for rel, s in statuses(exp).items():
            if rel not in done_first and s.get("state") == "running" and s.get("pid") and \
                    (s.get("checkpoint_epoch") or 0) >= 1:
                return rel, s["pid"]

    killed, pid = wait_for(a_checkpointed_running_run, proc, 150)
    os.kill(pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 1, out
    final = statuses(exp)
    assert final[killed]["state"] == "failed" and "SIGKILL" in final[killed]["error"], final[killed]
    assert all(s["state"] == "done" for rel, s in final.items() if rel != killed), final
    assert f"{killed}: worker killed by SIGKILL" in " ".join(out.split()), out

    # 3. rerun: only the killed run is left, and it resumes from its checkpoint
    res = cli(*args, timeout=180)
    assert res.returncode == 0, res.stdout + res.stderr
    said = " ".join(res.stdout.split())
    assert "8 runs" in said and "1 to resume" in said and "7 done (skipped)" in said, said
    assert f"[1/1] done {killed}" in said
    for rel, s in statuses(exp).items():
        assert s["state"] == "done", (rel, s)
        assert epochs_of(exp / rel) == [0, 2], rel  # no evaluation repeated or lost
        assert json.loads((exp / rel / "environment.json").read_text())["torch_threads"] == 1
    assert len(statuses(exp)) == 8
    for rel, log in logs_first.items():  # finished runs were not touched again
        assert (exp / rel / "eval.jsonl").read_bytes() == log
    # the run killed with SIGKILL and resumed ended as its config trained without a stop ends, bit for bit (CPU)
    from omp_bench.run.train import train_run

    train_run(rundir.read_config(exp / killed), tmp_path / "uninterrupted", show_progress=False)
    same_training(exp / killed, tmp_path / "uninterrupted")

    # 4. the same folders under another config are refused, with the reason, and left alone
    before = (exp / "mp1/metaworld-door-close/seed0/config.yaml").read_text()
    res = cli("run", "--tasks", "metaworld-door-close", "--methods", "mp1", "--seeds", "0", "--profile", "smoke",
              "--set", "train.epochs=3", "--results", str(results), "--experiment", "smoke")
    assert res.returncode == 1
    assert "holds a different config" in " ".join(res.stdout.split())
    assert (exp / "mp1/metaworld-door-close/seed0/config.yaml").read_text() == before
    res = cli("status", "--results", str(results))
    assert res.returncode == 0 and "conflict" in res.stdout


@pytest.mark.slow
def test_failed_runs_are_recorded_and_do_not_stop_the_sweep(cli, tmp_path, smoke_dataset):
    """Runs that fail while they train (here: a learning rate of 1e6 makes the loss non-finite) are recorded as
    failed with their error and traceback, and the sweep still finishes the others. (A missing dataset no longer
    gets that far: it is refused at planning.)"""
    results = tmp_path / "runs"
    res = cli("run", "--tasks", "metaworld-drawer-close", "--methods", "mp1", "--seeds", "0,1", "--profile", "smoke",
              "--set", "train.lr=1e6", "--set", "train.epochs=1", "--set", "eval.episodes=1", "--workers", "1",
              "--results", str(results), "--experiment", "broken", "--logger", "tensorboard", timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr
    st = statuses(results / "broken")
    assert len(st) == 2 and all(s["state"] == "failed" and "NonFiniteStep" in s["error"] for s in st.values()), st
    assert "Traceback" in (results / "broken/mp1/metaworld-drawer-close/seed1/error.log").read_text()
    assert "0 done, 2 failed" in " ".join(res.stdout.split())
    # --logger reached each worker: its TensorBoard file holds the evaluation at epoch 0, before the failing step
    for run_dir in (results / "broken/mp1/metaworld-drawer-close").iterdir():
        assert store.read_json_or_empty(rundir.logger_state_file(run_dir, "tensorboard")) == {"step": -1, "epoch": 0}
        assert list(rundir.tensorboard_dir(run_dir).glob("events.out.tfevents.*"))


def test_a_worker_started_inside_another_checkout_runs_this_omp_bench(tmp_path, monkeypatch):
    """`python -m` imports from its working directory first: a sweep started in another clone (a baseline
    worktree, its parent folder) had workers that trained with that clone's code. This one's worker runs."""
    other = tmp_path / "other-checkout"
    (other / "omp_bench" / "run").mkdir(parents=True)
    (other / "omp_bench" / "__init__.py").write_text("raise SystemExit(\"the other checkout's omp_bench\")\n")
    (other / "omp_bench" / "run" / "__init__.py").write_text("")
    monkeypatch.chdir(other)
    argv = executors.worker_command(tmp_path / "run")
    res = subprocess.run([*argv, "--help"], capture_output=True, text=True, timeout=120, cwd=other)
    assert res.returncode == 0, res.stderr
    assert "python -m omp_bench.run.worker" in res.stdout


def test_the_worker_reads_back_the_loggers_its_command_names(tmp_path):
    from omp_bench.run import worker

    argv = executors.worker_command(tmp_path, ("tensorboard", "wandb"))
    module = argv.index("-m") + 1
    assert argv[module] == "omp_bench.run.worker"
    assert worker.parse_args(argv[module + 1:]) == (str(tmp_path), ("tensorboard", "wandb"))
    assert worker.parse_args([str(tmp_path), "--tensorboard"]) == (str(tmp_path), ("tensorboard",))  # as before
    assert worker.parse_args([str(tmp_path)]) == (str(tmp_path), ())
    assert worker.logger_names(True) == ["tensorboard"] and worker.logger_names(False) == []  # a job pickled before


@pytest.mark.slow
def test_reevaluation_of_best_and_last_checkpoints_on_fresh_seeds(cli, tmp_path, smoke_dataset):
    from omp_bench.run import reeval
    from omp_bench.run import train

    cfg = config.resolve("mp1", "metaworld-drawer-close", 3, "smoke",
                         {"train": {"epochs": 2}, "eval": {"episodes": 1}})
    run_dir = tmp_path / "run"
    train.train_run(cfg, run_dir, show_progress=False)
    trained_seeds = {s for r in store.read_jsonl(run_dir / "eval.jsonl") for s in r["seeds"]}
    res = cli("eval", "--run", str(run_dir), "--episodes", "2", "--checkpoint", "last")
    assert res.returncode == 0, res.stderr
    last = json.loads((run_dir / "reeval-last.json").read_text())
    assert last["episodes"] == len(last["seeds"]) == len(last["per_episode"]) == 2
    assert not trained_seeds & set(last["seeds"])
    assert last["checkpoint_epoch"] == 2 and last["config_hash"] == cfg.config_hash()
    assert last["environment"]["device"] == "cpu" and last["environment"]["versions"]["torch"]
    assert last["success_rate"] == sum(last["per_episode"]) / 2
    # the rebuilt "last" policy is the EMA model the run exported at its end; "best" is best.pt's
    from safetensors.torch import load_file

    _, policy, _ = reeval.load_checkpoint_policy(run_dir, "last", "cpu")
    exported = load_file(str(run_dir / "export" / "model.safetensors"))
    assert set(policy.state_dict()) == set(exported)
    assert all(torch_equal(policy.state_dict()[k], exported[k]) for k in exported)
    best = reeval.reevaluate(run_dir, episodes=1, checkpoint="best")
    assert best["seeds"] == last["seeds"][:1]  # fixed seeds: any two re-evaluations are comparable
    assert best["checkpoint_epoch"] == torch_load_epoch(run_dir / "checkpoints" / "best.pt")
    with pytest.raises(UserError, match="unknown checkpoint 'middle'"):
        reeval.reevaluate(run_dir, checkpoint="middle")
    with pytest.raises(UserError, match="no checkpoints/best.pt"):
        (run_dir / "checkpoints" / "best.pt").unlink()
        reeval.reevaluate(run_dir, checkpoint="best")


def torch_equal(a, b):
    import torch

    return torch.equal(a, b)


def torch_load_epoch(path):
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)["epoch"]


def test_a_sweep_without_a_terminal_says_where_it_stands_every_heartbeat(tmp_path):
    import io

    from rich.console import Console

    runs = sweep.plan(spec(tmp_path))
    log = io.StringIO()
    live = progress.LiveProgress("exp", Console(file=log, force_terminal=False))
    live.on_sweep_start(runs, runs, {})
    live.HEARTBEAT_S = 0.0
    rundir.write_status(runs[0].dir, state="running", epoch=1, epochs=2)
    live.on_poll({runs[0].dir}, [])
    live.on_sweep_end()
    line = log.getvalue().strip()
    assert f"0/{len(runs)} ended (0 done, 0 failed); 1 running: {runs[0].rel} 1/2; ETA" in line, line


def test_status_shows_the_slurm_job_and_the_log_of_a_failed_run(tmp_path):
    import io

    from rich.console import Console

    runs = sweep.plan(spec(tmp_path))
    for r in runs:
        sweep.write_config(r)
    rundir.write_status(runs[0].dir, state="failed", error="ValueError: boom")
    rundir.write_scheduler(runs[0].dir, executor="slurm", job_id="41_0", stdout="/logs/41_0_0_log.out")
    out = io.StringIO()
    Console(file=out, width=250).print(progress.render(progress.collect(tmp_path / "runs")))
    row = next(line for line in out.getvalue().splitlines() if runs[0].rel in line)
    # no Slurm client (or the job left the queue): the job reads as ended
    assert "41_0 ended" in row and "ValueError: boom (log: /logs/41_0_0_log.out)" in row, row


def test_plain_progress_lines_in_a_log(capsys):
    from types import SimpleNamespace

    from omp_bench.run.train import _progress

    bar = _progress(True, 20, 0, SimpleNamespace(method="mp1", task="metaworld-reach", seed=3))
    for epoch in range(1, 21):
        bar.advance(0.5, None, 0.01)
        if epoch % 10 == 0:
            bar.evaluated(epoch, {"success_rate": 0.25, "episodes": 4, "eval_seconds": 2.0})
    bar.close()
    lines = capsys.readouterr().out.splitlines()
    assert all(": " in ln and "mp1 metaworld-reach seed 3" in ln for ln in lines)
    assert sum("epoch" in ln and "loss 0.5000" in ln for ln in lines) == 10  # every 2nd of 20 epochs
    assert sum("eval at epoch" in ln and "success 25% over 4 episodes" in ln for ln in lines) == 2
    assert "starting epoch 0/20" in lines[0]


def test_a_sweep_over_datasets_plans_one_unevaluated_task_per_dataset(tmp_path, robot_arrays):
    """--datasets a.zarr,b.zarr --no-eval: each dataset a task named after its file, its runs' configs naming it
    and never evaluating; planning sizes the network (the disk budget) from each dataset's own arrays."""
    from omp_bench.core import budget
    from omp_bench.data import convert

    convert.from_numpy(tmp_path / "arm.zarr", **robot_arrays(action=7, state=5))
    convert.from_numpy(tmp_path / "hand.zarr", **robot_arrays(action=24, state=30))
    runs = sweep.plan(spec(tmp_path, tasks=None, datasets=[str(tmp_path / "arm.zarr"), str(tmp_path / "hand.zarr")],
                           evaluate=False, experiment=None))
    assert [(r.method, r.task, r.seed) for r in runs] == [(m, t, s) for m in ("omp-dde", "mp1")
                                                         for t in ("arm", "hand") for s in (0, 10)]
    assert all(r.dir == tmp_path / "runs" / "datasets-smoke" / r.method / r.task / f"seed{r.seed}" for r in runs)
    assert {(r.task, r.cfg.data.dataset, r.cfg.eval.enabled) for r in runs} == {
        ("arm", str(tmp_path / "arm.zarr"), False), ("hand", str(tmp_path / "hand.zarr"), False)}
    assert all(r.hash == r.cfg.config_hash() for r in runs)
    sweep.check_inputs(runs, local=True)
    arm, hand = (budget.run_budget(r.template, r.task) for r in runs[:4:2])
    assert hand.parameters > arm.parameters and arm.evaluations == 0
