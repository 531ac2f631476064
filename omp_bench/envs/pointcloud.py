"""Depth image -> world-frame point cloud: back-projection, crop, farthest point sampling.

MuJoCo's offscreen renderer with depth enabled returns metric depth along the camera's optical axis, so the
back-projection is the plain pinhole model with focal f = H / (2 tan(fovy / 2)); the camera looks along its -z axis
with +y up. `cam_xmat`/`cam_xpos` take the points to the world frame, where the Meta-World table top is z = 0.
"""
from __future__ import annotations

import atexit
import os
import weakref
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from omp_bench.envs.fps import farthest_point_indices


@dataclass(frozen=True)
class CropBox:
    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        """Strict inequalities, as the references crop."""
        return np.all((xyz > np.asarray(self.low)) & (xyz < np.asarray(self.high)), axis=-1)


def camera_points(depth: np.ndarray, fovy_deg: float, principal: str = "centre") -> np.ndarray:
    """(H, W) metric depth -> (H*W, 3) points in the camera's MuJoCo/OpenGL frame (x right, y up, looking along -z),
    row-major pixel order. principal='centre' puts the principal point at the image centre ((W-1)/2, (H-1)/2);
    'dp3' at (W/2, H/2), as the references' Open3D intrinsics did (a half-pixel shift)."""
    h, w = depth.shape
    f = h / (2.0 * np.tan(np.deg2rad(fovy_deg) / 2.0))
    cx, cy = ((w - 1) / 2.0, (h - 1) / 2.0) if principal == "centre" else (w / 2.0, h / 2.0)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - cx) * depth / f
    y = -(v - cy) * depth / f  # image rows grow downwards, camera +y is up
    return np.stack([x, y, -depth], axis=-1).reshape(-1, 3)


def to_world(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    return points @ np.asarray(cam_mat).reshape(3, 3).T + cam_pos


def backproject(depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    """(H, W) metric depth -> (H*W, 3) world points."""
    return to_world(camera_points(depth, fovy_deg), cam_pos, cam_mat)


def farthest_point_sample(xyz: np.ndarray, n: int, start_idx: int = 0) -> np.ndarray:
    """Indices of n points by exact FPS, in selection order: the first k of them are themselves an FPS of k points,
    which is how a 1024-point stored cloud also serves a 512-point policy. Fewer points than n: all of them."""
    if len(xyz) <= n:
        return np.arange(len(xyz))
    return farthest_point_indices(xyz, n, start_idx)  # fpsample.fps_sampling's indices (envs/fps.py)


def make_cloud(xyz: np.ndarray, rgb: np.ndarray | None, box: CropBox, n_points: int) -> np.ndarray:
    """Crop, FPS to n_points, zero-pad if fewer survive: (n_points, 6) float32 xyz + rgb in [0, 1]."""
    keep = box.mask(xyz)
    xyz = xyz[keep]
    rgb = np.zeros_like(xyz) if rgb is None else rgb.reshape(-1, 3)[keep].astype(np.float64) / 255.0
    idx = farthest_point_sample(xyz, n_points)
    out = np.zeros((n_points, 6), dtype=np.float32)
    out[: len(idx), :3] = xyz[idx]
    out[: len(idx), 3:] = rgb[idx]
    return out


# Every camera still open. A script that forgets env.close() would otherwise leave its renderer to the garbage
# collector at interpreter shutdown, when MuJoCo's EGL module is already torn down and Renderer.__del__ prints
# "'NoneType' object has no attribute 'eglGetCurrentContext'" twice. atexit runs before module teardown, and runs
# its hooks last-registered first: ours is registered after the first renderer exists, so after mujoco.egl's own
# hook (eglTerminate, registered when the renderer imports it), and so it closes the cameras while EGL still works.
_OPEN_CAMERAS: weakref.WeakSet = weakref.WeakSet()


def _close_open_cameras() -> None:
    for camera in list(_OPEN_CAMERAS):
        camera.close()


_hook_registered = False


def _track(camera: "DepthCamera") -> None:
    global _hook_registered
    if not _hook_registered:
        atexit.register(_close_open_cameras)
        _hook_registered = True
    _OPEN_CAMERAS.add(camera)


class DepthCamera:
    """Renders depth (and optionally RGB) from one named camera of a MuJoCo model, headless (EGL by default)."""

    def __init__(self, model: mujoco.MjModel, camera: str, size: int):
        self.model = model
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"camera {camera!r} not in the model; cameras: {names}")
        self.size = size
        self.renderer = mujoco.Renderer(model, size, size)
        _track(self)

    def render(self, data: mujoco.MjData, rgb: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """-> (depth (H, W) float32 metres, rgb (H, W, 3) uint8 or None). Points are the caller's: each frame
        convention (world, the references') back-projects differently."""
        r = self.renderer
        r.enable_depth_rendering()
        r.update_scene(data, camera=self.cam_id)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        return depth, (self.render_color(data) if rgb else None)

    def render_color(self, data: mujoco.MjData) -> np.ndarray:
        """(H, W, 3) uint8 colour image of the camera (for clouds with colour and for rollout videos)."""
        r = self.renderer
        r.update_scene(data, camera=self.cam_id)
        # Software EGL renders shadows and reflections slowly (60 ms a frame at 128 px, 22 ms without);
        # colour is stored for inspection only, the encoder reads xyz.
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            r.scene.flags[flag] = False
        return r.render().copy()

    @property
    def fovy(self) -> float:
        return float(self.model.cam_fovy[self.cam_id])

    def world_points(self, depth: np.ndarray, data: mujoco.MjData) -> np.ndarray:
        return backproject(depth, self.fovy, data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id])

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()  # avoids an EGL error at interpreter exit
            self.renderer = None
        _OPEN_CAMERAS.discard(self)
