"""The method registry: name -> objective class (lazy "module:attr") + default settings.

Adding a method is one objective file and one entry here (docs/methods.md shows how). `defaults` are config
sections applied before the protocol profile: e.g. simple-dp3's smaller UNet.
"""
from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from typing import Any

from omp_bench.core.errors import unknown


@dataclass(frozen=True)
class MethodSpec:
    name: str
    objective: str  # "module:Class"
    description: str
    objective_defaults: dict[str, Any] = field(default_factory=dict)
    defaults: dict[str, Any] = field(default_factory=dict)  # other config sections (network, ...)

    def objective_class(self):
        module, attr = self.objective.split(":")
        return getattr(importlib.import_module(module), attr)

    def objective_settings(self, overrides: dict[str, Any]) -> dict[str, Any]:
        """The method's full objective settings (validated; unknown keys refused with the allowed ones named)."""
        merged = {**self.objective_defaults, **(overrides or {})}
        return dataclasses.asdict(self.objective_class().settings(merged))

    def build(self, settings: dict[str, Any]):
        cls = self.objective_class()
        return cls(cls.settings(settings))

    @property
    def nfe(self) -> int:
        return self.build(self.objective_settings({})).nfe


SIMPLE_DP3_NETWORK = {"down_dims": [128, 256, 384], "blocks_per_stage": 1, "mid_blocks": 1}

REGISTRY: dict[str, MethodSpec] = {m.name: m for m in [
    MethodSpec("omp-jvp", "omp_bench.methods.omp:OMP", "OMP, du/dt by forward-mode JVP (MeanFlow + DA + dispersive)",
               {"derivative": "jvp"}),
    MethodSpec("omp-dde", "omp_bench.methods.omp:OMP", "OMP, du/dt by central finite difference (eps 0.005)",
               {"derivative": "dde"}),
    MethodSpec("mp1", "baselines.mp1:MP1", "MP1: MeanFlow + dispersive loss, one step"),
    MethodSpec("flowpolicy", "baselines.flowpolicy:FlowPolicy", "FlowPolicy: consistency flow matching, one step"),
    MethodSpec("dp3", "baselines.dp3:DP3", "DP3: DDIM diffusion, 10 inference steps"),
    MethodSpec("simple-dp3", "baselines.dp3:DP3", "Simple DP3: DP3 with the small UNet",
               defaults={"network": SIMPLE_DP3_NETWORK}),
]}


def get(name: str) -> MethodSpec:
    if name not in REGISTRY:
        raise unknown("method", name, REGISTRY)
    return REGISTRY[name]


def names() -> list[str]:
    return list(REGISTRY)
