"""Meta-World v3 tasks (metaworld 3.x) with DP3's point-cloud observation and the scripted experts.

Goal-observable environments are used because the scripted experts read the goal from the last 3 observation
values (ML-style envs zero it). Every episode is seeded: `seeded_rand_vec` makes the object/goal layout a function
of `env.seed(s)` only, so an episode is reproducible across processes from its recorded seed.
"""
from __future__ import annotations

import mujoco
import numpy as np

from omp_bench.envs.base import Step
from omp_bench.envs.pointcloud import CropBox, DepthCamera, camera_points, make_cloud

# DP3's camera: corner2 moved to this position (the references' `cam_pos[2] = [0.6, 0.295, 0.8]`), 128 px.
CAMERA = "corner2"
CAMERA_POS = (0.6, 0.295, 0.8)
# Near/far planes, in MuJoCo's units of the model extent (the references' settings).
ZNEAR, ZFAR = 0.1, 1.5


def _rx(deg):
    a = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])


def _ry(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


# The references' frame (DP3's Meta-World wrapper, kept by FlowPolicy and MP1): their point-cloud generator meant to
# take camera points to the world but read the pose of camera 0 ('topview': identity orientation, at the origin),
# so their clouds are corner2's camera frame (OpenGL axes), then rotated by Rx(61.4) Ry(-7) and cropped there.
# Reproduced exactly, so datasets made by their scripts and ours share one frame.
REFERENCE_ROTATION = _rx(61.4) @ _ry(-7.0)
REFERENCE_CROP = CropBox(low=(-0.5, -1.5, -0.795), high=(1.0, -0.4, 100.0))
# The world frame (table top at z = 0): the workspace above the table plane, without floor and background.
WORLD_CROP = CropBox(low=(-0.6, 0.25, 0.003), high=(0.6, 1.05, 0.8))
CROP = REFERENCE_CROP
FRAMES = ("reference", "world")
DEFAULT_IMAGE_SIZE = 128
MAX_EPISODE_LENGTH = 500  # metaworld's own limit; stepping past it raises


def crop_box(frame: str) -> CropBox:
    """The crop of a point-cloud frame (`env.pc_frame`)."""
    if frame not in FRAMES:
        raise ValueError(f"unknown Meta-World point-cloud frame {frame!r}; allowed: {', '.join(FRAMES)}")
    return REFERENCE_CROP if frame == "reference" else WORLD_CROP


def v3_name(task: str) -> str:
    return f"{task}-v3"


def all_tasks() -> list[str]:
    import metaworld

    return sorted(name[: -len("-v3")] for name in metaworld.ALL_V3_ENVIRONMENTS)


def reference_success(flags: list[bool], n_obs_steps: int, n_action_steps: int) -> bool:
    """The references' episode success: their multi-step wrapper returns the infos of the last n_obs_steps steps of
    each executed chunk of n_action_steps, and the runner ORs those (MP1 gym_util/multistep_wrapper.py,
    env_runner/metaworld_runner.py). With n_action_steps <= n_obs_steps every step is seen."""
    chunks = [flags[i:i + n_action_steps] for i in range(0, len(flags), n_action_steps)]
    return any(any(chunk[-n_obs_steps:]) for chunk in chunks)


class MetaWorldEnv:
    """One Meta-World task. obs: point_cloud (n_points, 6), agent_pos (9,) = hand, right and left finger pads."""

    state_dim = 9
    action_dim = 4

    def __init__(self, task: str, n_points: int = 512, image_size: int | None = None, episode_length: int = 200,
                 success_rule: str | None = None, record: bool = False, color: bool = True,
                 frame: str | None = None, n_obs_steps: int = 2, n_action_steps: int = 3, render: bool = True):
        from metaworld import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.policies import ENV_POLICY_MAP

        if episode_length > MAX_EPISODE_LENGTH:
            raise ValueError(f"episode_length {episode_length} > metaworld's limit {MAX_EPISODE_LENGTH}")
        self.task = task
        self.n_points = n_points
        self.episode_length = episode_length
        self.success_rule = success_rule or "any"
        self.n_obs_steps, self.n_action_steps = int(n_obs_steps), int(n_action_steps)  # for the 'reference' rule
        self.frame = frame or "reference"
        self.crop = crop_box(self.frame)
        self.record = record
        self.color = color or record
        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{v3_name(task)}-goal-observable"](seed=0)
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.max_path_length = MAX_EPISODE_LENGTH
        self._expert = ENV_POLICY_MAP[v3_name(task)]()
        model = self._env.model
        model.vis.map.znear, model.vis.map.zfar = ZNEAR, ZFAR
        # render=False: observations are agent_pos alone, no camera (the experts act on the state, and a rendered
        # cloud costs most of a step: `experts report` rolls out every task this way)
        self.camera = DepthCamera(model, CAMERA, image_size or DEFAULT_IMAGE_SIZE) if render else None
        if render:
            model.cam_pos[self.camera.cam_id] = CAMERA_POS
        self._state: np.ndarray | None = None
        self._t = 0

    # -- observation ------------------------------------------------------------------------------------------
    def _agent_pos(self) -> np.ndarray:
        e = self._env
        return np.concatenate([e._get_site_pos("endEffector"), e._get_site_pos("rightEndEffector"),
                               e._get_site_pos("leftEndEffector")]).astype(np.float32)

    def observe(self) -> dict[str, np.ndarray]:
        if self.camera is None:
            return {"agent_pos": self._agent_pos()}
        depth, rgb = self.camera.render(self._env.data, rgb=self.color)
        points = (self.camera.world_points(depth, self._env.data) if self.frame == "world"
                  else self.reference_points(depth))
        obs = {"point_cloud": make_cloud(points, rgb, self.crop, self.n_points),
               "agent_pos": self._agent_pos()}
        if self.record:
            obs.update(img=rgb, depth=depth, full_state=self._state.astype(np.float32))
        return obs

    def color_frame(self) -> np.ndarray:
        """The observation camera's colour image now (rollout videos)."""
        return self.camera.render_color(self._env.data)

    def reference_points(self, depth: np.ndarray) -> np.ndarray:
        return camera_points(depth, self.camera.fovy, principal="dp3") @ REFERENCE_ROTATION.T

    # -- episode ----------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self._env.seed(int(seed))
        self._state, _ = self._env.reset()
        # metaworld's reset moves the goal site after its last kinematics pass, so the renderer would see the
        # previous episode's site positions (depth off by ~1e-5): recompute them, so an observation is a function
        # of this episode's seed alone (check_env's reset determinism; parallel evaluation equal to serial)
        mujoco.mj_forward(self._env.model, self._env.data)
        self._t = 0
        return self.observe()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        """observe=False: no render and no cloud (Step.obs None), for a step whose observation nobody reads."""
        if self._t >= self.episode_length:
            raise RuntimeError(f"episode over: {self.episode_length} steps taken; call reset")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._state, reward, _, _, info = self._env.step(action)
        self._t += 1
        return Step(self.observe() if observe else None, float(reward), bool(info["success"]))

    def episode_success(self, flags: list[bool]) -> float:
        """'any': success at any step (default). 'reference': the references' multi-step wrapper reported only the
        last n_obs_steps step infos of every executed chunk of n_action_steps (the last, cut-off chunk too)."""
        if self.success_rule == "any":
            return float(any(flags))
        if self.success_rule == "reference":
            return float(reference_success(flags, self.n_obs_steps, self.n_action_steps))
        raise ValueError(f"unknown Meta-World success_rule {self.success_rule!r}; allowed: any, reference")

    def expert_action(self) -> np.ndarray:
        return np.asarray(self._expert.get_action(self._state), dtype=np.float32)

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
        self._env.close()
