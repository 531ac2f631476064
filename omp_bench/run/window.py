"""Which steps' observations a policy reads: the evaluator renders and samples a point cloud only for those.

A policy decides at steps 0, Na, 2 Na, ... (Na = n_action_steps) and reads the window of the last No = n_obs_steps
observations, the reset's one repeated at the start. Observation s (s = 0 the reset's, s the one after step s) is
read iff some decision t has t - No < s <= t: with No = 2 and Na = 3 two of every three, with Na = 8 one in four.
Observing is free of side effects (a render and an exact FPS that starts at index 0, no random draw), so skipping
the others changes no action: tests/run/test_observe_window.py compares with observing every step."""
from __future__ import annotations

import numpy as np


def read_steps(episode_length: int, n_obs_steps: int, n_action_steps: int, every_step: bool = False) -> np.ndarray:
    """(episode_length + 1,) bool: whether observation s enters a decision's window (every_step: all True)."""
    read = np.full(episode_length + 1, every_step, dtype=bool)
    for t in range(0, episode_length, n_action_steps):
        read[max(0, t - n_obs_steps + 1):t + 1] = True
    return read


def check_chunk(actions_per_decision: int, n_action_steps: int) -> None:
    """The schedule assumes the policy executes n_action_steps actions per decision."""
    if actions_per_decision != n_action_steps:
        raise RuntimeError(f"the policy returned {actions_per_decision} actions per decision, not its "
                           f"n_action_steps {n_action_steps}: the observation schedule would be wrong")
