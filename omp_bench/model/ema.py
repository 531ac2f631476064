"""EMA of the policy's weights with DP3's warm-up schedule: decay = 1 - (1 + step)^-power, capped at max_value.

The schedule, the bookkeeping and the checkpointed state are diffusers.training_utils.EMAModel's (use_ema_warmup,
inv_gamma 1, no update_after_step), written out here: importing diffusers.training_utils costs about 1.5 s of
CPU (scipy.stats, diffusers' model zoo), paid again by every worker process that trains. tests/model/test_ema.py
holds both to EMAModel, and the state dict has EMAModel's keys, so checkpoints written either way load.

One copy of the weights, as DP3's own EMA keeps: the evaluated model (a full module, so that evaluation, checkpoints
and the export need no special handling) *is* the shadow, its parameters averaged in place. EMAModel keeps a shadow
list besides, which with a deep copy to evaluate made two extra copies (about 1 GB more than DP3 at the paper size).
"""
from __future__ import annotations

import copy

import torch
from torch import nn


# EMAModel's state entries that DP3's schedule fixes (warm-up with inv_gamma 1 from step 0, no floor): written so
# that a checkpoint's EMA state loads into EMAModel too, and checked when one is loaded
FIXED = {"min_decay": 0.0, "update_after_step": 0, "use_ema_warmup": True, "inv_gamma": 1.0}


class _Shadow:
    """EMAModel's state and schedule under FIXED: decay cap, power, step count and the shadow parameters, which
    here are the evaluated model's own weights, not copies."""

    def __init__(self, model: nn.Module, decay: float, power: float):
        self.model = model
        self.decay, self.power, self.optimization_step = decay, power, 0
        self.cur_decay_value = None

    @property
    def shadow_params(self) -> list[torch.Tensor]:
        """The evaluated model's weights, read each time (Module.to may give a parameter new storage)."""
        return [p.detach() for p in self.model.parameters()]

    def get_decay(self, optimization_step: int) -> float:
        """EMAModel.get_decay under FIXED: 0 at the first step, then 1 - (1 + step)^-power, capped at decay."""
        step = optimization_step - 1
        return 0.0 if step <= 0 else min(1 - (1 + step) ** -self.power, self.decay)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "optimization_step": self.optimization_step, "power": self.power, **FIXED,
                "shadow_params": self.shadow_params}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        """EMAModel.load_state_dict (every key optional, its type checks), refusing another schedule. The shadow
        is copied into this EMA's own tensors, so it lands on their device and dtype (a checkpoint is read to the
        CPU; the next step lerps the shadow into the run's weights), and nothing of `state` is kept: EMAModel's
        deep copy of the whole state is not needed."""
        for key, value in FIXED.items():
            if state.get(key, value) != value:
                raise ValueError(f"EMA state with {key}={state[key]!r}; this EMA runs DP3's schedule ({key}={value!r})")
        for key, kinds in (("decay", (float, int)), ("optimization_step", int), ("power", (float, int))):
            setattr(self, key, state.get(key, getattr(self, key)))
            if not isinstance(getattr(self, key), kinds):
                raise ValueError(f"Invalid {key}")
        if not 0.0 <= self.decay <= 1.0:
            raise ValueError("Decay must be between 0 and 1")
        shadow = state.get("shadow_params")
        if shadow is not None:
            if not isinstance(shadow, list) or not all(isinstance(p, torch.Tensor) for p in shadow):
                raise ValueError("shadow_params must be a list of Tensors")
            own = self.shadow_params
            if len(shadow) != len(own):
                raise ValueError(f"EMA state with {len(shadow)} shadow parameters for a model of {len(own)}")
            torch._foreach_copy_(own, shadow)  # casts to each weight's device and dtype


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_value: float = 0.9999):
        # the evaluated model, whose weights are the average: a copy of `model` (weights, buffers, settings) that
        # never trains. deepcopy does not carry nn.Module.compile's compiled call: under train.compile,
        # run/step.py's optimisation() compiles this copy's UNet too.
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self._shadow = _Shadow(self.model, decay=max_value, power=power)

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        """EMAModel.step's schedule and bookkeeping, with the average as one in-place foreach lerp over the
        trained tensors (frozen ones are copied): one fused launch on CUDA where a loop made one per tensor
        (about 172), and no weights-sized temporary as EMAModel's own update allocates every step (per tensor:
        0.9 s, foreach: 0.6 s of a 3 s step at the paper size on CPU, page faults mostly; lerp_: about 0.1 s).
        s + (1 - decay) (p - s) is EMAModel's s - (1 - decay) (s - p), equal to float rounding
        (tests/model/test_ema.py)."""
        shadow = self._shadow
        shadow.optimization_step += 1
        decay = shadow.get_decay(shadow.optimization_step)
        shadow.cur_decay_value = decay
        pairs = list(zip(self.model.parameters(), model.parameters(), strict=True))
        trained = [(s, p) for s, p in pairs if p.requires_grad]
        frozen = [(s, p) for s, p in pairs if not p.requires_grad]
        if trained:
            torch._foreach_lerp_(*map(list, zip(*trained)), 1.0 - decay)
        if frozen:
            torch._foreach_copy_(*map(list, zip(*frozen)))

    @torch.no_grad()
    def sync(self, model: nn.Module) -> nn.Module:
        """The evaluated model, with the buffers (the normaliser's statistics) of `model`, which the average does
        not cover: the weights already are the shadow."""
        for b_ema, b in zip(self.model.buffers(), model.buffers(), strict=True):
            b_ema.copy_(b)
        return self.model

    def state_dict(self) -> dict:
        return self._shadow.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self._shadow.load_state_dict(state)
