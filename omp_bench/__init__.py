"""omp-bench: train, evaluate and compare one-step generative robot policies from 3D point clouds."""
import os as _os

# Headless rendering: MuJoCo picks its GL backend when it is first imported, so this must come before any
# `import mujoco` (a user's own MUJOCO_GL, e.g. osmesa, is kept).
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"


def __getattr__(name: str):
    """`from omp_bench import load_policy` without importing torch on `import omp_bench` (planning and reading
    results never need it)."""
    if name == "load_policy":
        from omp_bench.model.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'omp_bench' has no attribute {name!r}")


__all__ = ["load_policy", "__version__"]

# Every task as `gymnasium.make("omp_bench/<task>")` once gymnasium is imported too (entry-point strings: no
# simulator is imported, and gymnasium itself only when the caller imports it).
from omp_bench.envs import gymnasium_hook as _gymnasium_hook  # noqa: E402

_gymnasium_hook.install()
