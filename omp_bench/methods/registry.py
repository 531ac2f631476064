"""The method registry: name -> objective class (lazy "module:attr"), default settings, and how tables show it.

Adding a method is one objective file and one entry here (docs/methods.md shows how). `defaults` are config
sections applied before the protocol profile: e.g. simple-dp3's smaller UNet. `display` is the method's name in
tables and figures, `table_order` its row's place (the paper's order; a method without one comes last, in
registry order). Importing this module imports no objective (and so no torch) until one is built.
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
    display: str = ""  # the name in tables and figures ("" = the registry name)
    table_order: int | None = None  # the row's place in tables (None: after the ordered ones)
    # whether its UNet embeds a second time (the objective's `uses_r`), known here so that planning can size the
    # network without importing the objective (tests/methods/test_registry.py holds the two equal)
    uses_r: bool = False

    @property
    def label(self) -> str:
        return self.display or self.name

    def objective_class(self):
        module, attr = self.objective.split(":")
        return getattr(importlib.import_module(module), attr)

    def objective_settings(self, overrides: dict[str, Any]) -> dict[str, Any]:
        """The method's full objective settings (validated; unknown keys refused with the allowed ones named)."""
        merged = {**self.objective_defaults, **(overrides or {})}
        return dataclasses.asdict(self.objective_class().make_settings(merged))

    def build(self, settings: dict[str, Any]):
        cls = self.objective_class()
        return cls(cls.make_settings(settings))

    @property
    def nfe(self) -> int:
        return self.build(self.objective_settings({})).nfe


SIMPLE_DP3_NETWORK = {"down_dims": [128, 256, 384], "blocks_per_stage": 1, "mid_blocks": 1}

REGISTRY: dict[str, MethodSpec] = {m.name: m for m in [
    MethodSpec("omp-jvp", "omp_bench.methods.omp:OMP", "OMP, du/dt by forward-mode JVP (MeanFlow + DA + dispersive)",
               {"derivative": "jvp"}, display="OMP-JVP", table_order=50, uses_r=True),
    MethodSpec("omp-dde", "omp_bench.methods.omp:OMP", "OMP, du/dt by central finite difference (eps 0.005)",
               {"derivative": "dde"}, display="OMP-DDE", table_order=60, uses_r=True),
    MethodSpec("mp1", "baselines.mp1:MP1", "MP1: MeanFlow + dispersive loss, one step", display="MP1",
               table_order=40, uses_r=True),
    MethodSpec("flowpolicy", "baselines.flowpolicy:FlowPolicy", "FlowPolicy: consistency flow matching, one step",
               display="FlowPolicy", table_order=30),
    MethodSpec("dp3", "baselines.dp3:DP3", "DP3: DDIM diffusion, 10 inference steps", display="DP3", table_order=10),
    MethodSpec("simple-dp3", "baselines.dp3:DP3", "Simple DP3: DP3 with the small UNet",
               defaults={"network": SIMPLE_DP3_NETWORK}, display="Simple DP3", table_order=20),
]}


def get(name: str) -> MethodSpec:
    if name not in REGISTRY:
        raise unknown("method", name, REGISTRY)
    return REGISTRY[name]


def names() -> list[str]:
    return list(REGISTRY)


def display_names() -> dict[str, str]:
    """registry name -> its name in tables and figures."""
    return {name: spec.label for name, spec in REGISTRY.items()}


def table_order() -> list[str]:
    """The registered methods' display names in the order of table rows."""
    ranked = sorted(enumerate(REGISTRY.values()), key=lambda i_spec: (
        i_spec[1].table_order is None, i_spec[1].table_order or 0, i_spec[0]))
    return [spec.label for _, spec in ranked]
