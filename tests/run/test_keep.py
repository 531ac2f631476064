"""What a run keeps (run/keep.py): the end of a run shrinks its folder to what core/budget.py says, survives a
kill between any two of its writes, and is recognised as done by a rerun, which trains nothing."""
from __future__ import annotations

import subprocess

import pytest
import torch

from omp_bench.core import budget, config, rundir, store
from omp_bench.run import keep, topk, train

pytestmark = pytest.mark.slow

# 2 epochs, an evaluation each (3), the top 2 kept (so one is pushed out), one 12-step episode an evaluation
SETTINGS = {"env": {"episode_length": 12}, "eval": {"episodes": 1},
            "train": {"epochs": 2, "eval_every": 1, "keep_top_k": 2}}


class Kill(BaseException):
    """A kill, as the run sees it (not an Exception, which it would record as a failure)."""


def cfg_of(dataset):
    return config.resolve("omp-dde", "metaworld-drawer-close", 0, "smoke",
                          config.deep_update(SETTINGS, {"data": {"dataset": str(dataset)}}))


@pytest.fixture(scope="module")
def _before_the_end(tmp_path_factory, smoke_dataset):
    """The run trained and evaluated to its last epoch, killed as its end began; read-only."""
    run_dir = tmp_path_factory.mktemp("keep") / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(keep, "finish", lambda *a, **k: (_ for _ in ()).throw(Kill()))
    with pytest.raises(Kill):
        train.train_run(cfg_of(smoke_dataset), run_dir, show_progress=False)
    mp.undo()
    return run_dir


@pytest.fixture
def before_the_end(_before_the_end, tmp_path):
    """A copy of it to finish, hard links kept (best.pt is one)."""
    subprocess.run(["cp", "-a", str(_before_the_end), str(tmp_path / "run")], check=True)
    return tmp_path / "run"


def finish_without_training(cfg, run_dir) -> list[str]:
    """Rerun the run; returns its events (a run that trains or evaluates says so)."""
    events = []
    status = train.train_run(cfg, run_dir, show_progress=False, on_event=lambda kind, **kw: events.append(kind))
    assert status["state"] == "done"
    assert not {"epoch", "eval"} & set(events), events
    return events


def assert_finished(cfg, run_dir, logs: dict) -> None:
    """The end state: the kept policies, a finished latest.pt, every checkpoint loadable, the logs untouched."""
    from omp_bench.model.policy import load_policy
    from omp_bench.run import reeval

    assert {p.name: p.read_bytes() for p in (rundir.eval_log(run_dir), rundir.train_log(run_dir))} == logs
    assert keep.is_finished(run_dir) and rundir.read_status(run_dir)["state"] == "done"
    export = load_policy(rundir.export_dir(run_dir)).state_dict()
    for name in ("last", "best"):
        _, policy, info = reeval.load_checkpoint_policy(run_dir, name, "cpu")
        assert info["checkpoint_precision"] == "float16"
        if name == "last" or info["checkpoint_epoch"] == cfg.epochs:
            assert all(torch.equal(policy.state_dict()[k], v) for k, v in export.items())
    ranked = [e for _, e in topk.ranked(run_dir)]
    assert len(ranked) == 2 and sorted(rundir.top_checkpoints(run_dir)) == sorted(ranked)
    for epoch, path in rundir.top_checkpoints(run_dir).items():
        _, policy, info = reeval.load_policy_file(run_dir, path, "top5", "cpu")
        assert info["checkpoint_epoch"] == epoch and info["checkpoint_precision"] == "float16"


def test_the_end_keeps_what_the_budget_says_and_a_rerun_trains_nothing(before_the_end, smoke_dataset):
    cfg, run_dir = cfg_of(smoke_dataset), before_the_end
    estimate = budget.run_budget(cfg)
    # while it runs: the whole training state in latest.pt, each kept policy at float16
    assert rundir.checkpoint_file(run_dir, "last").stat().st_size == pytest.approx(estimate.latest_bytes, rel=0.02)
    for path in rundir.top_checkpoints(run_dir).values():
        assert path.stat().st_size == pytest.approx(estimate.policy_bytes, rel=0.02)
    best = rundir.checkpoint_file(run_dir, "best")
    assert any(best.samefile(p) for p in rundir.top_checkpoints(run_dir).values())  # a link, not a copy
    assert budget.folder_bytes(run_dir) <= estimate.running_bytes
    logs = {p.name: p.read_bytes() for p in (rundir.eval_log(run_dir), rundir.train_log(run_dir))}

    finish_without_training(cfg, run_dir)  # resumes at the last epoch: nothing left to train
    assert_finished(cfg, run_dir, logs)
    measured = budget.folder_bytes(run_dir)
    last_ranks = cfg.epochs in rundir.top_checkpoints(run_dir)
    expected = estimate.final_bytes if last_ranks else estimate.final_worst_bytes
    assert measured == pytest.approx(expected, rel=0.03), (measured, expected)
    assert finish_without_training(cfg, run_dir) == []  # done: recognised from latest.pt, nothing loaded
    assert_finished(cfg, run_dir, logs)


def test_a_kill_between_any_two_writes_of_the_end_leaves_a_run_that_finishes(before_the_end, smoke_dataset,
                                                                           monkeypatch):
    """The end's writes (the latest checkpoint, the export, the last top-k entry, best.pt, latest.pt's
    bookkeeping): the rerun after a kill before the n-th of them, for every n, finishes the run, trains nothing and
    loses nothing. Each rerun starts the end again, so killing the k-th rerun at its k-th write reaches them all."""
    cfg, run_dir = cfg_of(smoke_dataset), before_the_end
    logs = {p.name: p.read_bytes() for p in (rundir.eval_log(run_dir), rundir.train_log(run_dir))}
    originals = {name: getattr(store, name) for name in ("atomic_torch_save", "replace_dir", "atomic_link")}
    killed = []
    for kill_at in range(10):
        writes = []

        def killing(name):
            def wrapped(*args, **kwargs):
                if len(writes) == kill_at:
                    raise Kill
                writes.append(name)
                return originals[name](*args, **kwargs)
            return wrapped

        with monkeypatch.context() as mp:
            for name in originals:
                mp.setattr(store, name, killing(name))
            try:
                train.train_run(cfg, run_dir, show_progress=False)
                break  # all its writes done before the kill point: the run has finished
            except Kill:
                killed.append(writes)
    # killed before the export, the last top-k entry's reference and latest.pt's bookkeeping (the rerun resumes
    # from the checkpoint of the last epoch, which it no longer writes again: run/train.py, `epoch != saved`)
    assert killed[:3] == [[], ["replace_dir"], ["replace_dir", "atomic_torch_save"]] and len(killed) >= 3, killed
    finish_without_training(cfg, run_dir)
    assert_finished(cfg, run_dir, logs)


def test_a_folder_from_before_these_settings_ends_as_it_did(before_the_end, smoke_dataset):
    """A config.yaml without train.kept_precision and train.keep_resume_state (written before them) reads back as
    float32 and the whole latest.pt kept: its end keeps the training state and a float32 export, and the last
    checkpoint re-evaluated is latest.pt's EMA shadow, the export's weights."""
    import yaml

    from omp_bench.model.policy import load_policy
    from omp_bench.run import reeval

    run_dir = before_the_end
    stored = yaml.safe_load(rundir.config_file(run_dir).read_text())
    for key in ("kept_precision", "keep_resume_state"):
        del stored["config"]["train"][key]
    rundir.config_file(run_dir).write_text(yaml.safe_dump(stored, sort_keys=False))
    cfg = rundir.read_config(run_dir)
    assert (cfg.train.kept_precision, cfg.train.keep_resume_state) == ("float32", True)
    assert cfg.config_hash() == stored["config_hash"]  # neither is in the hash: the folder keeps its identity
    assert train.train_run(cfg, run_dir, show_progress=False)["state"] == "done"
    assert not keep.is_finished(run_dir) and "optimizer" in train.load_checkpoint(rundir.checkpoint_file(run_dir,
                                                                                                          "last"))
    export = load_policy(rundir.export_dir(run_dir)).state_dict()
    _, policy, info = reeval.load_checkpoint_policy(run_dir, "last", "cpu")
    assert info["checkpoint_precision"] == "float32"
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in export.items())


def test_a_kept_policy_is_rounded_with_one_host_wait_and_keeps_what_float16_cannot_hold():
    """kept_state runs at every evaluation on the training device: it read each parameter's finite check on its
    own (a wait for the device per tensor, ten here, hundreds at the paper size); now one read answers them all.
    Counted on the meta device (bench/host_syncs.py); the rounding itself on the CPU."""
    from omp_bench.bench.host_syncs import HostSyncs

    net = torch.nn.Sequential(*[torch.nn.Linear(4, 4) for _ in range(5)]).to("meta")
    with HostSyncs() as syncs:
        kept = keep.kept_state(net, "float16")
    assert len(syncs.events) <= 1, syncs.events
    assert {v.dtype for v in kept.values()} == {torch.float16}
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2)).to("cpu")
    with torch.no_grad():
        net[0].weight[0, 0] = 1e6  # beyond float16's range
    kept = keep.kept_state(net, "float16")
    assert kept["0.weight"].dtype == torch.float32 and torch.equal(kept["0.weight"], net[0].weight)
    assert kept["0.bias"].dtype == torch.float16 and kept["1.weight"].dtype == torch.float16
    assert kept["1.running_mean"].dtype == torch.float32  # a buffer stays as it is
