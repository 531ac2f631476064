import shutil
from pathlib import Path

import pytest
import torch

from omp_bench.core import rundir, store
from omp_bench.run import train
from omp_bench.core.config import resolve

pytestmark = pytest.mark.slow


class Stop(BaseException):
    """A kill, as the run sees it: not an error (an Exception is recorded as `failed`), like the worker's Stopped."""


def train_until_killed(cfg, run_dir, at_epoch: int = 1) -> None:
    """Train until the evaluation at `at_epoch` is logged, then kill the run there."""
    def stop(kind, **kw):
        if kind == "eval" and kw["epoch"] == at_epoch:
            raise Stop

    with pytest.raises(Stop):
        train.train_run(cfg, run_dir, show_progress=False, on_event=stop)


def three_epochs():
    """3 smoke epochs; the finished run keeps its whole latest.pt, to compare a resumed run's training state with."""
    return resolve("omp-dde", "metaworld-drawer-close", 0, "smoke",
                   {"train": {"epochs": 3, "keep_resume_state": True}})


@pytest.fixture(scope="module")
def _killed_at_epoch_1(tmp_path_factory, smoke_dataset):
    """A 3-epoch smoke run killed at its epoch-1 evaluation, trained once for the module; read-only."""
    run_dir = tmp_path_factory.mktemp("killed") / "run"
    train_until_killed(three_epochs(), run_dir)
    return run_dir


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, smoke_dataset):
    """The same 3-epoch smoke run, never interrupted: what a resumed one must end as; read-only."""
    run_dir = tmp_path_factory.mktemp("uninterrupted") / "run"
    assert train.train_run(three_epochs(), run_dir, show_progress=False)["state"] == "done"
    return run_dir


@pytest.fixture
def killed_run(_killed_at_epoch_1, tmp_path):
    """The killed run copied into this test's own folder, to resume (or damage) there."""
    return Path(shutil.copytree(_killed_at_epoch_1, tmp_path / "run"))


def test_run_stopped_after_first_evaluation_resumes_without_repeating_or_losing(killed_run, uninterrupted,
                                                                                 same_training):
    cfg, run_dir = three_epochs(), killed_run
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
    environment = store.read_json_or_empty(run_dir / "environment.json")
    precision = environment["precision"]
    assert precision["matmul"] == "ieee" and precision["autocast"] is None  # CPU float32, no train.amp
    assert environment["rendering"]["egl_device"] is None  # a CPU run: MuJoCo's own choice of EGL device
    assert environment["device_choice"].startswith("auto -> cpu: no CUDA here")  # what auto chose, and why
    assert precision["dde_precision"] == "fp32"  # OMP-DDE's difference passes, for the captions
    assert (run_dir / "checkpoints" / "best.pt").exists() and (run_dir / "export" / "model.safetensors").exists()
    # and it trained on as if never stopped: weights, EMA, optimiser, RNG streams and logs bit for bit (CPU)
    same_training(run_dir, uninterrupted)


def test_a_line_written_after_the_last_checkpoint_is_dropped_on_resume(killed_run, uninterrupted, same_training):
    """A kill between the evaluation line and its checkpoint, or after training steps the checkpoint does not hold
    (a Slurm requeue mid-epoch), must not leave a duplicate in eval.jsonl or train.jsonl."""
    run_dir = killed_run
    store.append_jsonl(run_dir / "eval.jsonl", {"epoch": 2, "step": 10, "success_rate": 0.0})  # orphan line
    resumed_at = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)["step"]
    store.append_jsonl(run_dir / "train.jsonl", {"step": resumed_at + 1, "epoch": 1, "loss": 0.0})  # a lost step
    train.train_run(three_epochs(), run_dir, show_progress=False)
    evals = store.read_jsonl(run_dir / "eval.jsonl")
    assert [r["epoch"] for r in evals] == [0, 1, 2, 3]
    assert "seeds" in evals[2]  # epoch 2 evaluated again, not the orphan kept
    same_training(run_dir, uninterrupted)


@pytest.mark.filterwarnings("ignore:for .*copying from a non-meta parameter")
@pytest.mark.parametrize("written_with", ["fused", "loop"])
def test_a_checkpoint_read_to_the_cpu_resumes_a_run_on_another_device(_killed_at_epoch_1, written_with):
    """latest.pt is read to the CPU; a run on CUDA (the meta device stands in) must find every tensor of its next
    step on the policy's device and in its dtype, and take that step: the EMA lerps shadow into weight, the fused
    AdamW reads its step counts there, also from a checkpoint written with another optimizer_impl."""
    import torch

    from omp_bench.model.policy import build_policy
    from omp_bench.run.step import optimisation

    cfg = three_epochs()
    ck = train.load_checkpoint(_killed_at_epoch_1 / "checkpoints" / "latest.pt")
    for group in ck["optimizer"]["param_groups"]:
        group.update(fused=written_with == "fused", foreach=False)
    state = ck["policy"]
    policy = build_policy(cfg, state["norm.action.scale"].shape[0], state["norm.agent_pos.scale"].shape[0], "meta")
    optimizer, scheduler, ema = optimisation(cfg, policy, 100)
    train.restore(ck, policy, ema, optimizer, scheduler, torch.Generator(), "fused")
    touched = train.tensors_the_next_step_touches(policy, ema, optimizer)
    wrong = [(name, t.device, t.dtype) for name, t, like in touched
             if (t.device, t.dtype) != (like.device, like.dtype) or t.device.type != "meta"]
    assert not wrong, wrong
    assert optimizer.state, "the optimiser state was restored"
    for p in policy.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    ema.step(policy)


# A full pass over the smoke demos (no steps_per_epoch) at a batch that does not divide them; one episode an
# evaluation, a train.jsonl line every step.
FULL_PASS = {"train": {"epochs": 2, "steps_per_epoch": None, "batch_size": 48, "log_every": 1, "warmup_steps": 2},
             "eval": {"episodes": 1}}


def _windows(smoke_dataset, cfg) -> int:
    from omp_bench.data.replay import SequenceDataset

    h = cfg.horizon
    return len(SequenceDataset(smoke_dataset, h.horizon, h.n_obs_steps, h.n_action_steps))


def _counts_agree(run_dir, steps_per_epoch: int) -> None:
    """Evaluations at epochs 0, 1, 2 after 0, k, 2k steps, and the cosine schedule at exactly 0 after the last
    step: it was built for the steps trained (a schedule one step an epoch short or long ends off 0)."""
    evals = store.read_jsonl(run_dir / "eval.jsonl")
    assert [(r["epoch"], r["step"]) for r in evals] == [(e, e * steps_per_epoch) for e in (0, 1, 2)]
    log = store.read_jsonl(run_dir / "train.jsonl")
    assert [r["step"] for r in log] == list(range(1, 2 * steps_per_epoch + 1))
    assert log[-1]["lr"] == pytest.approx(0.0, abs=1e-12) and log[-2]["lr"] > 0


def test_an_epoch_keeps_its_partial_last_batch_and_resumes_counting_it(tmp_path, smoke_dataset):
    """drop_last false (paper, the references): ceil(N / batch) steps an epoch, the last batch smaller, through
    a kill and a resume from the checkpoint."""
    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", FULL_PASS)
    assert cfg.train.drop_last is False
    n = _windows(smoke_dataset, cfg)
    assert n % 48, n  # a partial last batch exists
    run_dir = tmp_path / "run"
    train_until_killed(cfg, run_dir)
    assert train.train_run(cfg, run_dir, show_progress=False)["state"] == "done"
    _counts_agree(run_dir, -(-n // 48))


def test_a_folder_from_before_drop_last_resumes_dropping_its_last_batch(tmp_path, smoke_dataset):
    """A config.yaml without train.drop_last (written before it existed) is run as it was: floor(N / batch)
    steps an epoch, under the hash it recorded (the worker reads the config back, then trains)."""
    from omp_bench.core.config import hash_of

    old = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", FULL_PASS).to_dict()
    del old["train"]["drop_last"]
    run_dir = tmp_path / "run"
    rundir.write_config(run_dir, hash_of(old), old)
    cfg = rundir.read_config(run_dir)
    assert cfg.train.drop_last is True and cfg.config_hash() == hash_of(old)
    assert train.train_run(cfg, run_dir, show_progress=False)["state"] == "done"
    _counts_agree(run_dir, _windows(smoke_dataset, cfg) // 48)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    from omp_bench.core.errors import UserError

    bad = tmp_path / "latest.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="corrupt checkpoint"):
        train.load_checkpoint(bad)
