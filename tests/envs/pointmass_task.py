"""A plugin task for the tests: a point mass on a plane reaching a goal, seen as a small point cloud.

Neither Meta-World nor Adroit: a gymnasium environment of a few lines that speaks omp-bench's contract (a Dict of
`point_cloud` (P, 6) and `agent_pos`, a [-1, 1] action box, info["success"]), registered with gymnasium when this
module is imported (`--tasks gym:pointmass_task:PointMass-v0`), with an expert that reads the goal from the cloud.
"""
from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

ENV_ID = "PointMass-v0"
BLOB = 8  # points per body: the mass (blue) and the goal (red), each a ring around its centre
FLOOR = 16  # grey points on a fixed grid
POINTS = 2 * BLOB + FLOOR
SPEED = 0.1  # distance per step at full action
REACH = 0.1  # success: the mass within this distance of the goal
ARENA = 1.0
EXPERT_GAIN = 4.0


class PointMassEnv(gymnasium.Env):
    metadata = {"render_modes": []}

    def __init__(self):
        low = np.tile(np.array([-2, -2, 0, 0, 0, 0], dtype=np.float32), (POINTS, 1))
        high = np.tile(np.array([2, 2, 0.1, 1, 1, 1], dtype=np.float32), (POINTS, 1))
        self.observation_space = spaces.Dict({"point_cloud": spaces.Box(low, high, dtype=np.float32),
                                              "agent_pos": spaces.Box(-2.0, 2.0, (2,), dtype=np.float32)})
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        angles = np.linspace(0, 2 * np.pi, BLOB, endpoint=False)
        self._ring = 0.03 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        g = np.linspace(-ARENA, ARENA, 4)
        self._floor = np.array([(x, y) for x in g for y in g])
        self.pos = self.goal = np.zeros(2)

    def _obs(self) -> dict:
        def body(centre, rgb, z):
            xy = centre + self._ring
            return np.hstack([xy, np.full((len(xy), 1), z), np.tile(rgb, (len(xy), 1))])

        cloud = np.vstack([body(self.pos, (0, 0, 1), 0.05), body(self.goal, (1, 0, 0), 0.0),
                           np.hstack([self._floor, np.zeros((FLOOR, 1)), np.full((FLOOR, 3), 0.5)])])
        return {"point_cloud": cloud.astype(np.float32), "agent_pos": self.pos.astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-ARENA, ARENA, 2)
        self.goal = self.np_random.uniform(-ARENA, ARENA, 2)
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + SPEED * np.clip(action, -1, 1), -ARENA, ARENA)
        distance = float(np.linalg.norm(self.pos - self.goal))
        return self._obs(), -distance, False, False, {"success": distance < REACH}


def expert(obs: dict) -> np.ndarray:
    """Towards the centre of the red points: the goal, as the cloud shows it."""
    cloud = obs["point_cloud"]
    red = (cloud[:, 3] > 0.9) & (cloud[:, 4] < 0.1)
    goal = cloud[red, :2].mean(axis=0)
    return np.clip(EXPERT_GAIN * (goal - obs["agent_pos"]), -1.0, 1.0)


def three_d_expert(obs: dict) -> np.ndarray:
    """A broken expert: 3-D actions for a 2-D task."""
    return np.zeros(3)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=PointMassEnv, max_episode_steps=40)


class WideActionEnv(PointMassEnv):
    """Breaks the contract: its actions are bounded by [-2, 2]."""

    def __init__(self):
        super().__init__()
        self.action_space = spaces.Box(-2.0, 2.0, (2,), dtype=np.float32)


if "WideAction-v0" not in gymnasium.registry:
    gymnasium.register("WideAction-v0", entry_point=WideActionEnv)


class StopAtGoalEnv(PointMassEnv):
    """Terminates on reaching the goal, before its episode length."""

    def step(self, action):
        obs, reward, _, truncated, info = super().step(action)
        return obs, reward, info["success"], truncated, info


if "StopAtGoal-v0" not in gymnasium.registry:
    gymnasium.register("StopAtGoal-v0", entry_point=StopAtGoalEnv, max_episode_steps=40)
