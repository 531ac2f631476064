"""EMA of the policy's weights with DP3's warm-up schedule: decay = 1 - (1 + step)^-power, capped at max_value.

The schedule, the bookkeeping and the checkpointed state are diffusers.training_utils.EMAModel's (use_ema_warmup,
inv_gamma 1, no update_after_step), written out here: importing diffusers.training_utils costs about 1.5 s of
CPU (scipy.stats, diffusers' model zoo), paid again by every worker process that trains. tests/model/test_ema.py
holds both to EMAModel, and the state dict has EMAModel's keys, so checkpoints written either way load. The
evaluated copy is a full module so that evaluation and checkpoints need no special handling.
"""
from __future__ import annotations

import copy

import torch
from torch import nn


# EMAModel's state entries that DP3's schedule fixes (warm-up with inv_gamma 1 from step 0, no floor): written so
# that a checkpoint's EMA state loads into EMAModel too, and checked when one is loaded
FIXED = {"min_decay": 0.0, "update_after_step": 0, "use_ema_warmup": True, "inv_gamma": 1.0}


class _Shadow:
    """EMAModel's state and schedule under FIXED: decay cap, power, step count and the shadow parameters."""

    def __init__(self, parameters, decay: float, power: float):
        self.shadow_params = [p.clone().detach() for p in parameters]
        self.decay, self.power, self.optimization_step = decay, power, 0
        self.cur_decay_value = None

    def get_decay(self, optimization_step: int) -> float:
        """EMAModel.get_decay under FIXED: 0 at the first step, then 1 - (1 + step)^-power, capped at decay."""
        step = optimization_step - 1
        return 0.0 if step <= 0 else min(1 - (1 + step) ** -self.power, self.decay)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "optimization_step": self.optimization_step, "power": self.power, **FIXED,
                "shadow_params": self.shadow_params}

    def load_state_dict(self, state: dict) -> None:
        """EMAModel.load_state_dict (every key optional, a deep copy, its type checks), refusing another schedule."""
        state = copy.deepcopy(state)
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
            self.shadow_params = shadow


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_value: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self._shadow = _Shadow(model.parameters(), decay=max_value, power=power)

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        """EMAModel.step's schedule and bookkeeping, with the average as one in-place lerp per tensor: EMAModel's
        own update allocates a temporary the size of the weights every step (per tensor: 0.9 s, foreach: 0.6 s of a
        3 s step at the paper size on CPU, page faults mostly; lerp_: about 0.1 s). s + (1 - decay) (p - s) is
        EMAModel's s - (1 - decay) (s - p), equal to float rounding (tests/model/test_ema.py)."""
        shadow = self._shadow
        shadow.optimization_step += 1
        decay = shadow.get_decay(shadow.optimization_step)
        shadow.cur_decay_value = decay
        for s, p in zip(shadow.shadow_params, model.parameters(), strict=True):
            if p.requires_grad:
                s.lerp_(p, 1.0 - decay)
            else:
                s.copy_(p)

    @torch.no_grad()
    def sync(self, model: nn.Module) -> nn.Module:
        """Write the shadow weights into the evaluated copy (buffers such as the normaliser come from model)."""
        for p_ema, s in zip(self.model.parameters(), self._shadow.shadow_params):
            p_ema.data.copy_(s.to(p_ema.device).data)
        for b_ema, b in zip(self.model.buffers(), model.buffers()):
            b_ema.copy_(b)
        return self.model

    def state_dict(self) -> dict:
        return self._shadow.state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Load a state dict (EMAModel's too), its shadow weights placed on their parameters' device and dtype:
        a checkpoint is read to the CPU, and the next step lerps each shadow into a parameter on the run's device."""
        self._shadow.load_state_dict(state)
        params = list(self.model.parameters())
        shadow = self._shadow.shadow_params
        if len(shadow) != len(params):
            raise ValueError(f"EMA state with {len(shadow)} shadow parameters for a model of {len(params)}")
        self._shadow.shadow_params = [s.to(p.device, p.dtype) for s, p in zip(shadow, params)]
