"""The environment interface every family implements, so the evaluator and demo writer never branch on it."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Step:
    # point_cloud (P, 6), agent_pos (D,), and with record=True: img, depth, full_state; None after
    # step(action, observe=False), when the caller will not read it (the evaluator: run/window.py)
    obs: dict[str, np.ndarray] | None
    reward: float
    success: bool  # this step's success flag (info['success'] / goal achieved)


class PointCloudEnv(Protocol):
    episode_length: int
    action_dim: int
    state_dim: int
    n_points: int

    def reset(self, seed: int) -> dict[str, np.ndarray]: ...

    def step(self, action: np.ndarray, observe: bool = True) -> Step: ...

    def expert_action(self) -> np.ndarray: ...

    def color_frame(self) -> np.ndarray: ...  # (H, W, 3) uint8 from the observation camera, for videos

    def close(self) -> None: ...
