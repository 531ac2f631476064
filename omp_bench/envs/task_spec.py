"""What a task is (`TaskSpec`) and the references' per-task defaults; apart from the registry (envs/tasks.py), so
that plugin tasks (envs/gym_tasks.py), which the registry resolves, build on it too."""
from __future__ import annotations

from dataclasses import dataclass

# The references' per-task protocol, the defaults of env.episode_length and data.points_stored:
# pen-v0 had 100 simulator steps (every other task 200); Adroit demos and evaluation used 512 points throughout,
# Meta-World demos 1024 (evaluated on 512, the references' own quirk).
REFERENCE_EPISODE_LENGTH = {"adroit-pen": 100}
DEFAULT_EPISODE_LENGTH = 200
FAMILY_POINTS_STORED = {"metaworld": 1024, "adroit": 512}


@dataclass(frozen=True)
class TaskSpec:
    name: str  # e.g. metaworld-reach
    family: str  # metaworld | adroit | gym (a plugin task)
    env_task: str  # the family's own name, e.g. reach (a plugin task: its gymnasium id)
    group: str  # easy | medium | hard | very-hard for Meta-World; the task itself for Adroit
    in_paper: bool

    @property
    def episode_length(self) -> int:
        """The reference episode length in simulator steps."""
        return REFERENCE_EPISODE_LENGTH.get(self.name, DEFAULT_EPISODE_LENGTH)

    @property
    def points_stored(self) -> int:
        return FAMILY_POINTS_STORED[self.family]
