"""The objective contract, checked on a plugin method when it is planned: a refusal in one line, before any run
starts, instead of a traceback in a worker's log an hour into a sweep.

An objective is an `Objective` subclass (omp_bench/methods/objective.py) whose `Settings` build from their
defaults, whose `nfe` is a positive int, whose `loss(net, x, cond)` returns a finite 0-dim tensor with a gradient
and a mapping of logged terms, and whose `sample(net, noise, cond)` returns a finite tensor of the noise's shape
in exactly `nfe` network calls. The check runs both on a tiny real UNet on the CPU (a few thousand weights, a batch
of 4; about 20 ms of CPU on one thread for tests/methods/plugin's ToyFlow, after torch is imported), under a forked
CPU RNG, so a run's random stream is the same whether its method was checked in its process or not.
"""
from __future__ import annotations

import inspect
import numbers

from omp_bench.core.errors import UserError
from omp_bench.core.imports import first_line

# the tiny problem: batch, chunk length (a multiple of 2 for the UNet's two stages), action and condition sizes
BATCH, HORIZON, ACTION_DIM, COND_DIM = 4, 4, 3, 8


class Broken(Exception):
    """What the check found wrong, in words (turned into the one-line UserError)."""


def check(name: str, target: str, origin: str, cls) -> None:
    """Refuse `cls` (what `target` names) in one line unless it keeps the objective contract."""
    try:
        _check(cls)
    except Broken as exc:
        where = origin if name == target else f"{target}, {origin}"
        raise UserError(f"method {name!r} ({where}) breaks the objective contract: {exc}") from None


def _check(cls) -> None:
    import torch

    from omp_bench.methods.objective import Objective

    if not (isinstance(cls, type) and issubclass(cls, Objective)):
        raise Broken(f"{cls!r} is not a subclass of omp_bench.methods.objective.Objective")
    if inspect.isabstract(cls):
        raise Broken(f"it does not implement {', '.join(sorted(cls.__abstractmethods__))} "
                     f"(an Objective needs nfe, loss and sample)")
    try:
        settings = cls.make_settings({})
    except Exception as exc:  # a pydantic bound (a UserError already), or a field without a default
        raise Broken(f"its Settings do not build from their defaults: "
                     f"{exc if isinstance(exc, UserError) else first_line(exc)}") from None
    objective = _call("building it", lambda: cls(settings))
    nfe = _call("nfe", lambda: objective.nfe)
    if isinstance(nfe, bool) or not isinstance(nfe, numbers.Integral) or nfe < 1:
        raise Broken(f"nfe must be a positive int (network calls per action chunk), not {nfe!r}")
    with torch.random.fork_rng(devices=[]):  # the CPU's stream, restored after; the tiny problem is on the CPU
        torch.default_generator.manual_seed(0)  # not torch.manual_seed, which would reseed CUDA's too
        net, calls = _tiny_unet(cls.uses_r)
        x = torch.rand(BATCH, HORIZON, ACTION_DIM) * 2 - 1  # a normalised action chunk, in [-1, 1]
        cond = torch.randn(BATCH, COND_DIM)
        _check_loss(_call("loss", lambda: objective.loss(net, x, cond)))
        calls.clear()
        noise = torch.randn(BATCH, HORIZON, ACTION_DIM)
        out = _call("sample", lambda: objective.sample(net, noise, cond))
        if not isinstance(out, torch.Tensor) or out.shape != noise.shape:
            got = f"shape {tuple(out.shape)}" if isinstance(out, torch.Tensor) else type(out).__name__
            raise Broken(f"sample must return a tensor of the noise's shape {tuple(noise.shape)}, not {got}")
        if not torch.isfinite(out).all():
            raise Broken("sample returned non-finite values")
        if len(calls) != nfe:
            raise Broken(f"sample called the network {len(calls)} times where nfe says {nfe}")


def _check_loss(result) -> None:
    import torch

    if not (isinstance(result, tuple) and len(result) == 2):
        raise Broken(f"loss must return (loss, metrics), not {type(result).__name__}")
    loss, metrics = result
    if not isinstance(loss, torch.Tensor) or loss.dim() != 0:
        got = f"a tensor of shape {tuple(loss.shape)}" if isinstance(loss, torch.Tensor) else type(loss).__name__
        raise Broken(f"loss must be a 0-dim tensor (a scalar), not {got}")
    if not torch.isfinite(loss):
        raise Broken(f"loss is not finite ({loss.item()}) on a random batch")
    if not loss.requires_grad:
        raise Broken("loss has no gradient (computed without the network, or under no_grad)")
    if not isinstance(metrics, dict) or not all(
            isinstance(k, str) and (isinstance(v, numbers.Real) or isinstance(v, torch.Tensor) and v.numel() == 1)
            for k, v in metrics.items()):
        raise Broken("loss's metrics must be a dict of name -> number or 0-dim tensor (the logged terms)")
    _call("loss.backward()", loss.backward)


def _tiny_unet(uses_r: bool):
    """A seeded UNet of a few thousand weights, and the list its forward hook appends to at each call."""
    from omp_bench.model.unet1d import ConditionalUnet1D

    net = ConditionalUnet1D(ACTION_DIM, COND_DIM, (16, 32), kernel_size=3, n_groups=4, step_embed_dim=16,
                            blocks_per_stage=1, mid_blocks=1, use_r_embedding=bool(uses_r))
    calls: list[None] = []
    net.register_forward_hook(lambda *_: calls.append(None))
    return net, calls


def _call(what: str, fn):
    try:
        return fn()
    except Broken:
        raise
    except Exception as exc:  # the plugin's own error: its type and first line
        raise Broken(f"{what} raised {first_line(exc)}") from None
