"""Adroit hand tasks (gymnasium-robotics AdroitHand{Hammer,Door,Pen}-v1) with DP3's point-cloud observation and
the DAPG experts.

Cameras. The references (DP3's mj_envs copy) rendered hammer and door from a `top` camera and pen from a
`vil_camera` placed closer than gymnasium-robotics' one. The v1 models have no `top` camera, so the v1 camera
`fixed` is moved to the references' `top` pose (hammer (0, 0, 1.1), door (0, 0, 1.5), looking straight down,
yawed 180 deg), and pen's `vil_camera` is moved from v1's (0, -1.2, 1.2) to the references' (0, -0.8, 0.8) with the
same 45 deg tilt. docs/experts.md shows the views.

Cloud frame. The references' generator took camera-frame points (Open3D intrinsics: principal point at (W/2, H/2))
and rotated them by the orientation of the model's *first* camera (`fixed`, Rx(45 deg)) at the world origin,
whatever camera rendered; then hammer and door applied their "transform" Rx(-45 deg) and a +1 z offset.
`reference_frame` reproduces that chain, so the references' crops apply unchanged: z > -0.099 (hammer), > -0.499
(door), > -0.79 (pen), which all mean "above the table top" in the world (z > 0.001, 0.001, 0.01).
In world terms: hammer and door clouds are (-x, -y, z - 0.1) and (-x, -y, z - 0.5); pen's are (x, y + 0.8, z - 0.8).

Steps. `episode_length` (the constructor argument, from `env.episode_length`) counts simulator steps, the same unit
as gymnasium's 200-step limit and Meta-World's episodes; with action repeat k the policy decides
episode_length / k times, and the env's `episode_length` attribute (what rollout loops count) is that number of
decisions. With the paper profile (200) and k = 2 that is the references' 100 decisions for hammer and door.
A decision's success flag is the goal flag after its last repeat, as in the references.
"""
from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported: headless rendering

import mujoco
import numpy as np

from omp_bench.core.errors import UserError, unknown
from omp_bench.envs.base import Step
from omp_bench.envs.pointcloud import CropBox, DepthCamera, camera_points, make_cloud

ENV_IDS = {"hammer": "AdroitHandHammer-v1", "door": "AdroitHandDoor-v1", "pen": "AdroitHandPen-v1"}
DEFAULT_IMAGE_SIZE = 84
DEFAULT_ACTION_REPEAT = 2
SUCCESS_RULES = ("end", "any")
# The 24 hand joints inside qpos (the references' robot state).
HAND_QPOS = {"pen": slice(None, -6), "door": slice(4, -2), "hammer": slice(2, -7)}
# Orientation of the references' first model camera (`fixed`): the rotation their generator applied to every cloud.
REF_CAM0_QUAT = (0.92388, 0.382683, 0.0, 0.0)
_C, _S = np.cos(np.radians(45)), np.sin(np.radians(45))
REF_TRANSFORM = ((1.0, 0.0, 0.0), (0.0, _C, _S), (0.0, -_S, _C))  # DP3's ADROIT_PC_TRANSFORM
_YAW_180 = (float(np.cos(3.14 / 2)), 0.0, 0.0, float(np.sin(3.14 / 2)))  # the `top` camera's euler="0 0 3.14"


@dataclass(frozen=True)
class View:
    camera: str  # the v1 camera rendered from, moved to the references' pose
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # w, x, y, z
    transform: tuple | None  # the references' rotation applied after their generator (None: identity)
    offset: tuple[float, float, float]
    crop_z: float  # keep z > crop_z in the references' frame (their min bound; x, y bounds +-10 cut nothing)


VIEWS = {
    "hammer": View("fixed", (0.0, 0.0, 1.1), _YAW_180, REF_TRANSFORM, (0.0, 0.0, 1.0), -0.099),
    "door": View("fixed", (0.0, 0.0, 1.5), _YAW_180, REF_TRANSFORM, (0.0, 0.0, 1.0), -0.499),
    "pen": View("vil_camera", (0.0, -0.8, 0.8), REF_CAM0_QUAT, None, (0.0, 0.0, 0.0), -0.79),
}


def _quat_mat(quat) -> np.ndarray:
    q = np.asarray(quat, dtype=np.float64)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
    return mat.reshape(3, 3)


def reference_frame(view: View) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) taking camera-frame points p (x right, y up, z backwards) to the references' cloud frame A p + b:
    A = T R0 with R0 the first camera's orientation and T the references' transform, b their offset."""
    t = np.asarray(view.transform) if view.transform is not None else np.eye(3)
    return t @ _quat_mat(REF_CAM0_QUAT), np.asarray(view.offset, dtype=np.float64)


def crop_box(view: View) -> CropBox:
    return CropBox(low=(-10.0, -10.0, view.crop_z), high=(10.0, 10.0, 10.0))


def _make_gym_env(env_id: str):
    import gymnasium as gym

    # Its import prints a notice about the *Dense* Adroit variants' rewards (not used here) on every run.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    # The unwrapped env: our own loop owns the episode length (gymnasium's TimeLimit would count repeats).
    return gym.make(env_id).unwrapped


class AdroitEnv:
    """One Adroit task. obs: point_cloud (n_points, 6), agent_pos (24,) = the hand's joint positions."""

    state_dim = 24

    def __init__(self, task: str, n_points: int = 512, image_size: int | None = None, episode_length: int = 200,
                 success_rule: str | None = None, action_repeat: int | None = None, record: bool = False,
                 color: bool = False):
        if task not in ENV_IDS:
            raise unknown("Adroit task", task, ENV_IDS)
        self.task = task
        self.n_points = n_points
        self.success_rule = success_rule or "end"
        if self.success_rule not in SUCCESS_RULES:
            raise UserError(f"unknown Adroit success_rule {self.success_rule!r}; allowed: {', '.join(SUCCESS_RULES)}")
        self.action_repeat = int(action_repeat or DEFAULT_ACTION_REPEAT)
        if self.action_repeat < 1 or episode_length < self.action_repeat or episode_length % self.action_repeat:
            raise UserError(f"Adroit episode_length {episode_length} (simulator steps) must be a positive multiple "
                            f"of action_repeat {self.action_repeat}")
        self.env_steps = int(episode_length)
        self.episode_length = self.env_steps // self.action_repeat  # policy decisions per episode
        self.record = record
        self.color = color or record
        self._env = _make_gym_env(ENV_IDS[task])
        self.action_dim = int(self._env.action_space.shape[0])
        self.view = VIEWS[task]
        model = self._env.model
        self.camera = DepthCamera(model, self.view.camera, image_size or DEFAULT_IMAGE_SIZE)
        model.cam_pos[self.camera.cam_id] = self.view.pos
        model.cam_quat[self.camera.cam_id] = self.view.quat
        self._rotation, self._offset = reference_frame(self.view)
        self.crop = crop_box(self.view)
        self._expert = None
        self._obs: np.ndarray | None = None
        self._t = 0

    # -- observation ------------------------------------------------------------------------------------------
    def _agent_pos(self) -> np.ndarray:
        return self._env.data.qpos[HAND_QPOS[self.task]].astype(np.float32)

    def observe(self) -> dict[str, np.ndarray]:
        depth, rgb = self.camera.render(self._env.data, rgb=self.color)
        obs = {"point_cloud": make_cloud(self.reference_points(depth), rgb, self.crop, self.n_points),
               "agent_pos": self._agent_pos()}
        if self.record:
            obs.update(img=rgb, depth=depth, full_state=self._obs.astype(np.float32))
        return obs

    def color_frame(self) -> np.ndarray:
        """The observation camera's colour image now (rollout videos)."""
        return self.camera.render_color(self._env.data)

    def reference_points(self, depth: np.ndarray) -> np.ndarray:
        """(H*W, 3) points of a depth image in the references' cloud frame."""
        points = camera_points(depth, self.camera.fovy, principal="dp3")
        return points @ self._rotation.T + self._offset

    # -- episode ----------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self._obs, _ = self._env.reset(seed=int(seed))
        self._t = 0
        return self.observe()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        """observe=False: no render and no cloud (Step.obs None), for a step whose observation nobody reads."""
        if self._t >= self.episode_length:
            raise RuntimeError(f"episode over: {self.episode_length} decisions taken; call reset")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        reward = 0.0
        for _ in range(self.action_repeat):
            self._obs, r, _, _, info = self._env.step(action)
            reward += float(r)
        self._t += 1
        return Step(self.observe() if observe else None, reward, bool(info["success"]))

    def episode_success(self, flags: list[bool]) -> float:
        """'end' (default, the references): the mean of the last two decisions' goal flags, so 0.5 is possible.
        'any': success at any decision."""
        if self.success_rule == "any":
            return float(any(flags))
        return float(np.mean(flags[-2:])) if flags else 0.0

    def expert_action(self) -> np.ndarray:
        """The DAPG policy's mean action on the gym observation, clipped to the action box like env.step does."""
        if self._expert is None:
            from omp_bench.envs import experts

            self._expert = experts.load(self.task)
        return np.clip(self._expert(self._obs), -1.0, 1.0).astype(np.float32)

    def close(self) -> None:
        self.camera.close()
        self._env.close()
