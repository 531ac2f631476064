"""omp-bench: train, evaluate and compare one-step generative robot policies from 3D point clouds."""

__version__ = "0.1.0"
