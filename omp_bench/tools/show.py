"""One observation of a task, drawn: the camera image beside three orthographic views of its point cloud.

For checking a task's camera, crop and cloud frame by eye (`omp-bench show --task T --out pc.png`). The expert can
act for a few steps first so the picture shows the scene mid-task.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from omp_bench.envs import tasks
from omp_bench.core.errors import UserError
from omp_bench.core.store import atomic_write_bytes

# (title, horizontal axis, vertical axis) of the three projections; axes index xyz of the cloud's frame
VIEWS = (("top (x, y)", 0, 1), ("front (x, z)", 0, 2), ("side (y, z)", 1, 2))
AXIS_NAMES = "xyz"
FORMATS = ("png", "pdf", "svg", "jpg")


def capture(task: str, seed: int = 0, points: int = 1024, steps: int = 0, image_size: int | None = None) -> dict:
    """Reset the task's env with `seed`, let the expert act `steps` times, return that observation (with img)."""
    from omp_bench.core.config import EnvConfig

    env = tasks.make_env(task, EnvConfig(image_size=image_size), n_points=points, record=True, color=True)
    try:
        obs = env.reset(seed)
        steps = min(int(steps), env.episode_length)
        for _ in range(steps):
            obs = env.step(env.expert_action()).obs
    finally:
        env.close()
    return obs


def figure(obs: dict, title: str, flip_image: bool = False):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pc = obs["point_cloud"]
    real = np.any(pc[:, :3] != 0, axis=1)  # zero rows are padding
    xyz, rgb = pc[real, :3], np.clip(pc[real, 3:6], 0, 1)
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2))
    if "img" in obs:
        axes[0].imshow(obs["img"][::-1] if flip_image else obs["img"])
        axes[0].set_title(f"camera image {obs['img'].shape[1]}x{obs['img'].shape[0]}"
                          + (" (flipped for display)" if flip_image else ""))
    else:  # a plugin task (envs/gym_tasks.py) observes its cloud alone
        axes[0].text(0.5, 0.5, "no camera image\n(the task observes its cloud alone)", ha="center", va="center")
    axes[0].axis("off")
    for ax, (name, h, v) in zip(axes[1:], VIEWS):
        ax.scatter(xyz[:, h], xyz[:, v], c=rgb, s=4, linewidths=0)
        ax.set_title(name)
        ax.set_xlabel(AXIS_NAMES[h])
        ax.set_ylabel(AXIS_NAMES[v])
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(f"{title}: {int(real.sum())} of {len(pc)} points inside the crop")
    fig.tight_layout()
    return fig


def show(task: str, out: Path, seed: int = 0, points: int = 1024, steps: int = 0,
         image_size: int | None = None) -> Path:
    import matplotlib.pyplot as plt

    spec = tasks.get(task)  # a UserError for an unknown name before any env is built
    fmt = Path(out).suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise UserError(f"unknown image format {Path(out).suffix!r} of --out {out}; allowed: {', '.join(FORMATS)}")
    obs = capture(task, seed, points, steps, image_size)
    # Meta-World's corner2 renders upside down (the stored images keep that); the cloud is unaffected.
    fig = figure(obs, f"{task} seed {seed}, step {steps}", flip_image=spec.family == "metaworld")
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=110)
    plt.close(fig)
    atomic_write_bytes(Path(out), buf.getvalue())
    return Path(out)
