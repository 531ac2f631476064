"""Task suites: named lists of tasks (suites/<name>.yaml, or a file of the user's: `core.resources`), optionally
split into the groups a table reports.

A suite file holds a `description` and either `tasks:` (a list of task names; each task's group is its registry
group) or `groups:` (a mapping group -> list of task names, in table order). Every name is checked against the
task registry when the suite is loaded, so a typo fails before any run starts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from omp_bench.envs import tasks
from omp_bench.core import resources
from omp_bench.core.config import load_yaml
from omp_bench.core.errors import UserError, unknown

KEYS = {"description", "tasks", "groups"}


@dataclass(frozen=True)
class Suite:
    name: str
    tasks: list[str]
    group_of: dict[str, str] = field(default_factory=dict)  # task -> group
    description: str = ""

    @property
    def groups(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for t in self.tasks:
            out.setdefault(self.group_of[t], []).append(t)
        return out


def available_suites() -> list[str]:
    """The task suites in suites/ and the user's folders (protocol profiles and ablation grids live in their
    subfolders)."""
    return resources.names("suite")


def _names(value, where: str) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise UserError(f"{where} must be a non-empty list of task names")
    return value


def load_suite(name: str) -> Suite:
    """A suite by name (suites/<name>.yaml) or by the path of a YAML file."""
    path = resources.find("suite", name)
    data = load_yaml(path)
    extra = set(data) - KEYS
    if extra:
        raise unknown(f"key in suite {path}", sorted(extra)[0], KEYS)
    if ("tasks" in data) == ("groups" in data):
        raise UserError(f"suite {path} must have exactly one of 'tasks' (a list) or 'groups' (group -> list)")
    group_of: dict[str, str] = {}
    if "tasks" in data:
        entries = [(t, None) for t in _names(data["tasks"], f"'tasks' in {path}")]
    else:
        groups = data["groups"]
        if not isinstance(groups, dict) or not groups:
            raise UserError(f"'groups' in suite {path} must map group names to lists of task names")
        entries = [(t, str(g)) for g, ts in groups.items() for t in _names(ts, f"group {g!r} in {path}")]
    registry = tasks.registry()
    for task, group in entries:
        if task not in registry:
            raise unknown(f"task in suite {path.name}", task, registry)
        if task in group_of:
            raise UserError(f"task {task!r} appears twice in suite {path}")
        group_of[task] = group or registry[task].group
    return Suite(name=path.stem, tasks=[t for t, _ in entries], group_of=group_of,
                 description=" ".join(str(data.get("description", "")).split()))
