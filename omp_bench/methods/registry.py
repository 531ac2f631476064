"""The method registry: name -> objective class (lazy "module:attr"), default settings, and how tables show it.

Adding a method to omp-bench is one objective file and one entry here (docs/methods.md shows how). `defaults` are
config sections applied before the protocol profile: e.g. simple-dp3's smaller UNet. `display` is the method's
name in tables and figures, `table_order` its row's place (the paper's order; a method without one comes last, in
registry order). Importing this module imports no objective (and so no torch) until one is built.

A method from outside omp-bench (a plugin: an entry point of the group `omp_bench.methods`, or `module:Class`
named as the method) goes through `get` like a built-in: omp_bench/methods/plugins.py finds and imports it,
omp_bench/methods/contract.py refuses it in one line when it breaks the objective contract, and it is then a
MethodSpec like any other, kept for the rest of the process.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from omp_bench.core.errors import UserError
from omp_bench.core.imports import import_module
from omp_bench.methods import plugins

BUILT_IN = "built in"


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
    origin: str = BUILT_IN  # built in | entry point of <distribution> <version> | module path

    @property
    def label(self) -> str:
        return self.display or self.name

    def objective_class(self):
        module, attr = self.objective.split(":")
        return getattr(import_module(module), attr)

    def objective_settings(self, overrides: dict[str, Any]) -> dict[str, Any]:
        """The method's full objective settings (validated; unknown keys refused with the allowed ones named)."""
        merged = {**self.objective_defaults, **(overrides or {})}
        return dataclasses.asdict(self.objective_class().make_settings(merged))

    def build(self, settings: dict[str, Any]):
        cls = self.objective_class()
        return cls(cls.make_settings(settings))

    def provenance(self) -> dict[str, str | None]:
        """Where the method's code comes from (a run's environment.json keeps it beside the package versions)."""
        out = {"name": self.name, "objective": self.objective, "origin": self.origin}
        if self.origin != BUILT_IN:
            out["file"] = plugins.source_file(self.objective_class())
        return out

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


_PLUGINS: dict[str, MethodSpec] = {}  # the plugin methods loaded and checked in this process


def get(name: str) -> MethodSpec:
    """The method of that name: built in, an entry point's, or a `module:Class` (imported and checked against the
    objective contract the first time it is asked for); anything else is one line naming what is allowed."""
    if name in REGISTRY:
        return REGISTRY[name]
    if name not in _PLUGINS:
        _PLUGINS[name] = _plugin(name)
    return _PLUGINS[name]


def _plugin(name: str) -> MethodSpec:
    from omp_bench.methods import contract

    if plugins.is_module_path(name):
        target, origin = name, "module path"
    else:
        declared = plugins.entry_point(name)
        if declared is None:
            shown = ", ".join(sorted(names()))
            raise UserError(f"unknown method {name!r}; allowed: {shown}, or module:Class (an Objective subclass, "
                            f"e.g. mylab.flows:MyFlow)")
        target, origin = declared.target, declared.origin
    cls = plugins.load_class(name, target, origin)
    contract.check(name, target, origin, cls)
    doc = (cls.__doc__ or "").strip().splitlines()
    return MethodSpec(name, target, doc[0] if doc else cls.__name__, uses_r=bool(cls.uses_r), origin=origin)


def refresh() -> None:
    """Forget the entry points found and the plugins loaded so far (after a distribution was installed, or a test
    put one on sys.path)."""
    plugins.entry_points.cache_clear()
    _PLUGINS.clear()


def is_built_in(name: str) -> bool:
    return name in REGISTRY


def names() -> list[str]:
    """Every method that `--methods all` means: the built-in ones, then the entry points' (a name that a
    built-in method has already is the built-in's: `omp-bench list methods` shows the entry point as shadowed)."""
    return list(REGISTRY) + [n for n in plugins.entry_points() if n not in REGISTRY]


def listing() -> list[tuple[str, MethodSpec | None, str]]:
    """(name, its spec or None, where it comes from or why it cannot be used) for every built-in and every entry
    point, for `omp-bench list methods`: a broken plugin is listed with its refusal, not fatal to the list."""
    rows: list[tuple[str, MethodSpec | None, str]] = [(n, s, s.origin) for n, s in REGISTRY.items()]
    for name, declared in plugins.entry_points().items():
        if name in REGISTRY:
            rows += [(name, None, f"{e.origin} ({e.target}): not used, a built-in method has this name")
                     for e in declared]
            continue
        try:
            spec = get(name)
            rows.append((name, spec, f"{spec.origin} ({spec.objective})"))
        except UserError as exc:
            rows.append((name, None, str(exc)))
    return rows


def display_names() -> dict[str, str]:
    """registry name -> its name in tables and figures."""
    return {name: spec.label for name, spec in REGISTRY.items()}


def table_order() -> list[str]:
    """The registered methods' display names in the order of table rows."""
    ranked = sorted(enumerate(REGISTRY.values()), key=lambda i_spec: (
        i_spec[1].table_order is None, i_spec[1].table_order or 0, i_spec[0]))
    return [spec.label for _, spec in ranked]
