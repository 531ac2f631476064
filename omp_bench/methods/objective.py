"""The generative objective interface: how the UNet is trained and how an action chunk is sampled.

Every method is the same `Policy` (encoder + UNet) with one of these; objectives know nothing of environments.
`net(z, t, cond, r=None, return_features=False)` is the UNet; `x` is the normalised action chunk (B, T, A).
"""
from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import torch

from omp_bench.core.errors import UserError, unknown
from omp_bench.core.validation import build


class Objective(abc.ABC):
    """The base of every method's objective. A concrete subclass sets `Settings` (a dataclass: a pydantic
    dataclass of its typed, bounded settings, defaults = the reference code's) and `uses_r`, and implements `nfe`,
    `loss` and `sample`; the checks in `__init_subclass__` refuse a subclass that does not, at import."""

    Settings: ClassVar[type]
    uses_r: ClassVar[bool] = False  # whether the UNet embeds a second time (MeanFlow's r)
    renamed: ClassVar[dict[str, str]] = {}  # old setting name -> its new name (refused with the new one named)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if any(getattr(getattr(cls, name, None), "__isabstractmethod__", False) for name in _ABSTRACT):
            return  # an intermediate base: checked in its concrete subclasses
        settings = getattr(cls, "Settings", None)
        if settings is None or not dataclasses.is_dataclass(settings):
            raise TypeError(f"objective {cls.__name__} needs a Settings dataclass, not {settings!r}")
        if not isinstance(cls.uses_r, bool):
            raise TypeError(f"objective {cls.__name__}: uses_r must be a bool, not {cls.uses_r!r}")

    def __init__(self, settings):
        self.settings = settings  # an instance of Settings

    @classmethod
    def make_settings(cls, overrides: dict[str, Any] | None = None):
        """A validated Settings from overrides of its defaults (an unknown key is refused, naming the allowed)."""
        names = {f.name for f in dataclasses.fields(cls.Settings)}
        for key in overrides or {}:
            if key in cls.renamed:
                raise UserError(f"objective.{key} was renamed objective.{cls.renamed[key]}; "
                                f"use objective.{cls.renamed[key]}={overrides[key]}")
            if key not in names:
                raise unknown(f"{cls.__name__} objective setting", f"objective.{key}", names)
        return build(cls.Settings, overrides or {}, prefix="objective.")

    @property
    @abc.abstractmethod
    def nfe(self) -> int:
        """Network evaluations per predicted action chunk."""

    @abc.abstractmethod
    def loss(self, net, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The training loss on a normalised action chunk x (B, T, A) given cond (B, C), and its logged terms as
        detached 0-dim tensors (never `.item()`: the training step reads them all in its one transfer)."""

    @abc.abstractmethod
    def sample(self, net, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """An action chunk (B, T, A), normalised, from noise of that shape."""


_ABSTRACT = ("nfe", "loss", "sample")
