"""omp-bench: train, evaluate and compare one-step generative robot policies from 3D point clouds."""
import os as _os

# Headless rendering: MuJoCo picks its GL backend when it is first imported, so this must come before any
# `import mujoco` (a user's own MUJOCO_GL, e.g. osmesa, is kept).
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
