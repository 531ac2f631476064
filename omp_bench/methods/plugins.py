"""Methods from outside omp-bench: an `Objective` subclass named on the command line as `module:Class`, or
declared by an installed distribution under the entry-point group `omp_bench.methods` (entry name = method name,
value = `module:Class`). The registry (omp_bench/methods/registry.py) asks this module for any name it does not
hold, so a plugin is planned, trained, tabled and re-evaluated like a built-in method; docs/methods.md shows how
to write one.

Finding the entry points reads every installed distribution's metadata (tens of milliseconds), so it happens
only when a name is not built in, or when every method is listed (`--methods all`, `omp-bench list methods`).
"""
from __future__ import annotations

import functools
import re
import sys
from dataclasses import dataclass
from importlib import metadata

from omp_bench.core.errors import UserError
from omp_bench.core.imports import load_object

GROUP = "omp_bench.methods"
# an entry name is a method name: a run folder's name, so one that needs no quoting in a shell
ENTRY_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=-]*$")


def is_module_path(name: str) -> bool:
    """Whether a method name is the `module:Class` form (an entry name or a built-in never holds a colon)."""
    return ":" in name


@dataclass(frozen=True)
class EntryPoint:
    name: str
    target: str  # module:Class
    distribution: str  # "name version" of the distribution that declares it

    @property
    def origin(self) -> str:
        return f"entry point of {self.distribution}"


@functools.cache
def entry_points() -> dict[str, list[EntryPoint]]:
    """Entry name -> every declaration of it in the group (two distributions may declare the same name)."""
    out: dict[str, list[EntryPoint]] = {}
    for ep in metadata.entry_points(group=GROUP):
        dist = getattr(ep, "dist", None)
        who = f"{dist.metadata['Name']} {dist.version}" if dist is not None else "an unnamed distribution"
        found = EntryPoint(ep.name, ep.value.replace(" ", ""), who)
        if found not in out.get(ep.name, []):  # the same distribution seen twice on sys.path counts once
            out.setdefault(ep.name, []).append(found)
    return out


def entry_point(name: str) -> EntryPoint | None:
    """The one declaration of a method name, None when no distribution declares it; a name declared twice (or
    not a plain folder name) is refused, naming the distributions."""
    found = entry_points().get(name)
    if not found:
        return None
    if len({e.target for e in found}) > 1:
        raise UserError(f"method {name!r} is declared by more than one entry point in {GROUP}: "
                        + "; ".join(f"{e.target} ({e.distribution})" for e in found)
                        + "; uninstall one, or name the one you mean as module:Class")
    if not ENTRY_NAME.match(name):
        raise UserError(f"method {name!r} ({found[0].origin}) is not a plain folder name (letters, digits, "
                        f". _ + = -, not starting with . or -): rename the entry point")
    return found[0]


def load_class(name: str, target: str, origin: str):
    """The object `module:Class` names (not yet checked to be an Objective: contract.check does that), imported
    with the working directory importable (core/imports.import_module, which passes it on to the workers)."""
    return load_object(target, f"method {name!r} ({origin})", "module:Class", "mylab.flows:MyFlow")


def source_file(obj) -> str | None:
    """The file that defines a plugin's class (recorded in a run's environment.json)."""
    module = sys.modules.get(getattr(obj, "__module__", ""))
    return getattr(module, "__file__", None)
