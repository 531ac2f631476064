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
        self._shadow.step(model.parameters())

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
