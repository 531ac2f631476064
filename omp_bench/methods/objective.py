"""The generative objective interface: how the UNet is trained and how an action chunk is sampled.

Every method is the same `Policy` (encoder + UNet) with one of these; objectives know nothing of environments.
`net(z, t, cond, r=None, return_features=False)` is the UNet; `x` is the normalised action chunk (B, T, A).
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch

from omp_bench.core.errors import unknown
from omp_bench.core.validation import build


class Objective:
    Settings: ClassVar[type]  # a pydantic dataclass of the objective's typed, bounded settings (defaults = the
    # reference code's)
    uses_r: ClassVar[bool] = False  # whether the UNet embeds a second time (MeanFlow's r)

    def __init__(self, settings):
        self.s = settings

    @classmethod
    def settings(cls, overrides: dict[str, Any] | None = None):
        names = {f.name for f in dataclasses.fields(cls.Settings)}
        for key in overrides or {}:
            if key not in names:
                raise unknown(f"objective setting 'objective.{key}' for {cls.__name__}", key, names)
        return build(cls.Settings, overrides or {}, prefix="objective.")

    @property
    def nfe(self) -> int:
        """Network evaluations per predicted action chunk."""
        raise NotImplementedError

    def loss(self, net, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    def sample(self, net, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError
