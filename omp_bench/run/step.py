"""The training step: forward, backward, gradient clip, optimiser, scheduler, EMA and the step's metrics.

One function, used by the training loop, both profilers and the tests, so that what is timed and measured is what
training runs. A non-finite loss or gradient raises `NonFiniteStep` before the optimiser touches the weights, so
the last good state (and checkpoint) survives. The step reads the device once (core/transfer.py): after backward,
the loss, the gradient norm and every logged term in one transfer, which the finite check and the log both use.
"""
from __future__ import annotations

import contextlib
import math

import torch

from omp_bench.core.errors import UserError
from omp_bench.core.transfer import read_scalars


class NonFiniteStep(UserError):
    """A loss or gradient that is NaN or infinite: the run stops with its step and loss terms in the error."""


def train_step(policy, batch: dict, optimizer, scheduler=None, ema=None, grad_clip: float | None = None,
               step: int | None = None, amp: bool = False) -> dict:
    """One optimisation step on `batch`. Returns the objective's metrics plus `grad_norm` (before clipping).

    grad_clip None: no clipping (the references never clip); the norm is still measured and logged.
    amp: the loss's forward passes under bf16 autocast (weights, gradients and optimiser stay float32; bf16 needs
    no loss scaling)."""
    with autocast(policy, amp):
        loss, metrics = policy.compute_loss(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = gradient_norm(list(policy.parameters()), grad_clip)
    # the step's one read of the device, after the host has queued the whole forward and backward and before the
    # optimiser, which only a finite step may run: the check needs the loss and the norm, the log every term, and
    # one transfer of a few floats costs what one of two does
    loss_value, grad_value, *terms = read_scalars([loss.detach(), grad_norm, *metrics.values()])
    terms = dict(zip(metrics, terms))
    if not (math.isfinite(loss_value) and math.isfinite(grad_value)):
        optimizer.zero_grad(set_to_none=True)
        what = "loss" if not math.isfinite(loss_value) else f"gradient (norm {grad_value})"
        raise NonFiniteStep(f"non-finite {what} at step {step}: {_terms(terms)}")
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    if ema is not None:
        ema.step(policy)
    return {**terms, "grad_norm": round(grad_value, 6)}


def gradient_norm(parameters: list, grad_clip: float | None) -> torch.Tensor:
    """The gradients' total 2-norm before clipping (a device tensor), clipping them to `grad_clip` if given: what
    clip_grad_norm_ does, without multiplying every gradient by 1 when there is no clip."""
    norm = torch.nn.utils.get_total_norm([p.grad for p in parameters if p.grad is not None])
    if grad_clip is not None:
        torch.nn.utils.clip_grads_with_norm_(parameters, grad_clip, norm)
    return norm


def schedule_steps(cfg, steps_per_epoch: int) -> int:
    """Steps the learning-rate schedule spans: train.lr_schedule_epochs (default: the run's epochs) epochs. A schedule
    longer than the run never anneals: MP1's code trained 1005 epochs of a 3000-epoch schedule."""
    return (cfg.train.lr_schedule_epochs or cfg.epochs) * steps_per_epoch


def optimisation(cfg, policy, total_steps: int):
    """The optimiser, learning-rate schedule and EMA that training uses for `policy`, from cfg.train:
    AdamW, a cosine schedule with linear warm-up over `total_steps`, DP3's EMA. Returns (optimizer, scheduler, ema).
    Training and both profilers build them here, so a profiled step carries the same state as a trained one.
    With train.compile the EMA's evaluated policy runs a compiled UNet too: the EMA's copy of the policy loses the
    trained one's compiled call (a deep copy drops it), and evaluation would run eagerly."""
    from omp_bench.model.ema import EMA

    t = cfg.train
    optimizer = torch.optim.AdamW(policy.parameters(), lr=t.lr, betas=tuple(t.betas), weight_decay=t.weight_decay,
                                  **optimizer_kernel(t.optimizer_impl))
    scheduler = get_cosine_schedule_with_warmup(optimizer, t.warmup_steps, total_steps)
    ema = EMA(policy, t.ema_power, t.ema_max)
    if t.compile:
        ema.model.compile_unet()  # lazy: compiled at the first evaluation
    return optimizer, scheduler, ema


def get_cosine_schedule_with_warmup(optimizer, num_warmup_steps: int, num_training_steps: int):
    """diffusers.optimization's schedule of that name (half a cosine cycle), without importing diffusers, which
    costs every training process about 1.5 s of CPU (tests/run/test_step.py holds the two equal)."""
    def lr_lambda(step: int) -> float:
        if step < num_warmup_steps:
            return float(step) / float(max(1, num_warmup_steps))
        progress = float(step - num_warmup_steps) / float(max(1, num_training_steps - num_warmup_steps))
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))  # diffusers' num_cycles 0.5

    return torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda)


def optimizer_kernel(impl: str) -> dict:
    """torch.optim's flags for train.optimizer_impl. At the paper size on CPU the per-tensor loop (torch's CPU
    default) took 2.0 s of a 5.4 s step and the fused kernel 0.3 s; the update is the same to float rounding."""
    return {"fused": impl == "fused", "foreach": impl == "foreach"}


def use_optimizer_kernel(optimizer, impl: str) -> None:
    """After optimizer.load_state_dict, which restores the kernel flags the checkpoint was written with: the run's
    train.optimizer_impl decides (it is outside the config hash, so a resumed run may name another)."""
    for group in optimizer.param_groups:
        group.update(optimizer_kernel(impl))


def autocast(policy, enabled: bool):
    """bf16 autocast on the device type of the policy's weights (CUDA or CPU), or a no-op context when disabled
    (then the step asks nothing of `policy` beyond compute_loss and parameters: the toys train any nn.Module)."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=next(policy.parameters()).device.type, dtype=torch.bfloat16)


def _terms(metrics: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items())
