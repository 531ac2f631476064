"""The GPU-ready step, checked on the CPU: bf16 autocast trains (and is off by default), torch.compile is off by
default and keeps the checkpoint keys, and the dataset sits where batches are trained on without changing them."""
import pytest
import torch

from omp_bench.bench.profiling import build, synthetic_batch
from omp_bench.core.config import resolve
from omp_bench.data.replay import DEVICE_SHARE, placement
from omp_bench.run.step import optimisation, train_step


def test_amp_and_compile_are_off_by_default_under_every_profile():
    for profile in ("paper", "quick", "smoke"):
        cfg = resolve("omp-jvp", "metaworld-reach", 0, profile)
        assert cfg.train.amp is False and cfg.train.compile is False


def test_bf16_autocast_trains_every_derivative_form_on_the_cpu():
    for method, over in (("omp-jvp", {}), ("omp-dde", {}), ("mp1", {"jvp_mode": "mp1"}), ("dp3", {})):
        cfg = resolve(method, "metaworld-reach", 0, "smoke", {"objective": over})
        torch.manual_seed(0)
        policy = build(cfg, "cpu")
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
        batch = synthetic_batch(cfg, 8, 64, "cpu")
        before = {k: v.clone() for k, v in policy.state_dict().items()}
        losses = [train_step(policy, batch, opt, grad_clip=1.0, amp=True)["loss"] for _ in range(3)]
        assert all(torch.isfinite(torch.tensor(losses))), (method, losses)
        # weights and their updates stay float32: autocast changes the forward's matmuls only
        assert all(p.dtype == torch.float32 for p in policy.parameters())
        changed = [k for k, v in policy.state_dict().items() if not torch.equal(v, before[k])]
        assert any(k.startswith("unet.") for k in changed) and any(k.startswith("encoder.") for k in changed)
        # the same step without autocast gives a loss of the same size (bf16 keeps about 3 significant digits)
        torch.manual_seed(1)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            l16 = policy.compute_loss(batch)[0].item()
        torch.manual_seed(1)
        l32 = policy.compute_loss(batch)[0].item()
        assert abs(l16 - l32) <= 0.1 * abs(l32) + 1e-3, (method, l16, l32)


def test_compile_keeps_the_unets_checkpoint_keys():
    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke")
    policy = build(cfg, "cpu")
    keys = list(policy.state_dict())
    policy.compile_unet()  # lazy: compiles at the first call, so this test compiles nothing
    assert list(policy.state_dict()) == keys


@pytest.mark.parametrize("compiled", [True, False])
def test_with_train_compile_the_evaluated_ema_policy_runs_a_compiled_unet(compiled):
    """The policy that training evaluates and exports (`ema.sync`) calls its UNet through torch.compile when
    train.compile is on: the EMA's deep copy had dropped the compiled call. Checked on the wiring (nn.Module.compile
    is lazy), so nothing is compiled here."""
    cfg = resolve("mp1", "metaworld-reach", 0, "smoke", {"train": {"compile": compiled}})
    policy = build(cfg, "cpu")
    if compiled:
        policy.compile_unet()  # as training does
    _, _, ema = optimisation(cfg, policy, total_steps=10)
    evaluated = ema.sync(policy)
    assert (evaluated.unet._compiled_call_impl is not None) is compiled
    assert list(evaluated.state_dict()) == list(policy.state_dict())  # checkpoints and exports keep their keys


def test_dataset_placement_by_device_and_free_memory():
    assert placement(10**9, "cpu", None) == "host"
    assert placement(int(DEVICE_SHARE * 8e9), "cuda", int(8e9)) == "device"
    assert placement(int(DEVICE_SHARE * 8e9) + 1, "cuda", int(8e9)) == "pinned"
    assert placement(10**9, "mps", None) == "device"


def _batch_tensors(batch: dict) -> dict[str, torch.Tensor]:
    return {"point_cloud": batch["obs"]["point_cloud"], "agent_pos": batch["obs"]["agent_pos"],
            "action": batch["action"]}


def test_device_placement_moves_the_buffer_and_gathers_each_batch_there(smoke_dataset):
    """Placement 'device' on a machine without an accelerator: the meta device stands in for one (not CUDA, so the
    whole buffer goes there, as on MPS). Every tensor moves, and a batch is gathered there with the host's shapes
    and dtypes; a batch gathered on the host, or a buffer left there, fails (meta tensors have no values to
    compare: the CUDA test below compares them)."""
    from omp_bench.data.replay import SequenceDataset

    ds = SequenceDataset(smoke_dataset, 4, 2, 3)
    ids = torch.tensor([0, 3, 7])
    host = _batch_tensors(ds.batch(ids))
    assert ds.to_device("meta") == "device" and ds.placement == "device"
    assert {t.device.type for t in ds.tensors().values()} == {"meta"}
    placed = _batch_tensors(ds.batch(ids))
    for key, t in placed.items():
        assert (t.device.type, t.shape, t.dtype) == ("meta", host[key].shape, host[key].dtype), key


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("where", ["device", "pinned"])
def test_batches_are_the_same_in_every_placement_on_cuda(smoke_dataset, monkeypatch, where):
    from omp_bench.data import replay

    if where == "pinned":
        monkeypatch.setattr(replay, "DEVICE_SHARE", 0.0)  # no dataset fits: it stays on the host, page-locked
    ds = replay.SequenceDataset(smoke_dataset, 4, 2, 3)
    ids = torch.tensor([0, 3, 7])
    host = _batch_tensors(ds.batch(ids))
    assert ds.to_device("cuda") == where
    assert ds.point_cloud.is_cuda == (where == "device") and ds.point_cloud.is_pinned() == (where == "pinned")
    placed = _batch_tensors(ds.batch(ids))
    for key, t in placed.items():
        assert t.is_cuda and torch.equal(t.cpu(), host[key]), key
