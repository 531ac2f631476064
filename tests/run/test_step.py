"""train.optimizer_impl: fused, foreach and the per-tensor loop are the same AdamW update (outside the config hash
for that reason); a resumed optimiser runs the kernel its run names, not the one its checkpoint was written with."""
import pytest
import torch

from omp_bench.bench.profiling import build, synthetic_batch
from omp_bench.core.config import resolve
from omp_bench.run.step import optimisation, train_step, use_optimizer_kernel

IMPLS = ("fused", "foreach", "loop")


def _trained(impl: str, steps: int = 3):
    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke", {"train": {"optimizer_impl": impl}})
    torch.manual_seed(0)
    policy = build(cfg, "cpu")
    batch = synthetic_batch(cfg, 8, 64, "cpu")
    optimizer, scheduler, ema = optimisation(cfg, policy, total_steps=100)
    for i in range(steps):
        torch.manual_seed(100 + i)
        train_step(policy, batch, optimizer, scheduler, ema)
    return cfg, policy, optimizer


def test_optimizer_kernels_give_the_same_weights_to_rounding():
    weights = {impl: [p.detach().clone() for p in _trained(impl)[1].parameters()] for impl in IMPLS}
    for impl in ("fused", "foreach"):
        for a, b in zip(weights[impl], weights["loop"]):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(a, b) for a, b in zip(weights["loop"], _fresh_weights()))  # the steps moved them


def _fresh_weights():
    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke", {})
    torch.manual_seed(0)
    return [p.detach() for p in build(cfg, "cpu").parameters()]


@pytest.mark.parametrize("impl", IMPLS)
def test_the_kernel_is_recorded_in_the_config_but_not_in_its_hash(impl):
    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke", {"train": {"optimizer_impl": impl}})
    assert cfg.to_dict()["train"]["optimizer_impl"] == impl
    assert cfg.config_hash() == resolve("omp-dde", "metaworld-reach", 0, "smoke", {}).config_hash()


def test_a_loaded_optimizer_runs_the_runs_kernel():
    _, policy, loop = _trained("loop", steps=1)
    state = loop.state_dict()
    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke", {})  # default: fused
    fused, _, _ = optimisation(cfg, policy, total_steps=100)
    fused.load_state_dict(state)
    assert fused.param_groups[0]["fused"] is False  # load_state_dict brought the checkpoint's flags back
    use_optimizer_kernel(fused, cfg.train.optimizer_impl)
    assert fused.param_groups[0]["fused"] is True and fused.param_groups[0]["foreach"] is False


def test_unknown_optimizer_impl_is_refused():
    from omp_bench.core.errors import UserError

    with pytest.raises(UserError, match="optimizer_impl"):
        resolve("omp-dde", "metaworld-reach", 0, "smoke", {"train": {"optimizer_impl": "fast"}})


def test_cosine_schedule_with_warmup_is_diffusers_own():
    from diffusers.optimization import get_cosine_schedule_with_warmup as reference

    from omp_bench.run.step import get_cosine_schedule_with_warmup

    for warmup, total in ((5, 15), (0, 7), (3, 3), (2, 40)):
        lrs = []
        for make in (get_cosine_schedule_with_warmup, reference):
            opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.5)
            sched, seen = make(opt, warmup, total), []
            for _ in range(total + 2):
                seen.append(opt.param_groups[0]["lr"])
                opt.step()
                sched.step()
            lrs.append(seen)
        assert lrs[0] == lrs[1], (warmup, total)


class _Spoilt(torch.nn.Module):
    """A loss that is NaN (`nan_loss`), or finite with an infinite gradient (d sqrt(w - 1) / dw at w = 1)."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(3))

    def compute_loss(self, batch):
        loss = (self.w - 1).sqrt().sum() + batch["offset"]
        return loss, {"loss": loss.detach(), "part": (self.w * 2).sum().detach()}


@pytest.mark.parametrize("offset, message", [(float("nan"), r"non-finite loss at step 7: loss=nan, part=6$"),
                                             (0.0, r"non-finite gradient \(norm inf\) at step 7: loss=0, part=6$")])
def test_a_non_finite_loss_or_gradient_stops_the_step_before_the_optimiser_touches_anything(offset, message):
    """The one read of the device comes after backward, and the optimiser, schedule and EMA run only on a finite
    loss and gradient norm: the weights, the optimiser's state and the schedules stay as they were."""
    from omp_bench.model.ema import EMA
    from omp_bench.run.step import NonFiniteStep

    model = _Spoilt()
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: 1.0)
    ema = EMA(model)
    before_ema = [s.clone() for s in ema.state_dict()["shadow_params"]]
    with pytest.raises(NonFiniteStep, match=message):
        train_step(model, {"offset": torch.tensor(offset)}, optimizer, scheduler, ema, grad_clip=1.0, step=7)
    assert torch.equal(model.w.detach(), torch.ones(3)) and model.w.grad is None
    assert optimizer.state_dict()["state"] == {} and scheduler.last_epoch == 0
    assert ema.state_dict()["optimization_step"] == 0
    assert all(torch.equal(a, b) for a, b in zip(ema.state_dict()["shadow_params"], before_ema))
