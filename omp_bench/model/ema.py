"""EMA of the policy's weights with DP3's warm-up schedule: decay = 1 - (1 + step)^-power, capped at max_value.

diffusers.training_utils.EMAModel implements the same schedule; it is used for the shadow update, and the
evaluated copy is a full module so that evaluation and checkpoints need no special handling.
"""
from __future__ import annotations

import copy

import torch
from diffusers.training_utils import EMAModel
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_value: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self._shadow = EMAModel(model.parameters(), decay=max_value, min_decay=0.0, update_after_step=0,
                                use_ema_warmup=True, inv_gamma=1.0, power=power)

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
        self._shadow.copy_to(self.model.parameters())
        for b_ema, b in zip(self.model.buffers(), model.buffers()):
            b_ema.copy_(b)
        return self.model

    def state_dict(self) -> dict:
        return self._shadow.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self._shadow.load_state_dict(state)
