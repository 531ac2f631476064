"""The environment of one AsyncVectorEnv worker process (run/vector_eval), built without torch.

Every worker is a freshly spawned interpreter, so whatever it imports before its first step every worker of every
run pays. This module imports only the standard library, and a worker then only gymnasium and the simulator:
unpickling a factory defined in run/vector_eval imported torch too (about 1.8 s of CPU per worker, more than the
environment and its renderer). AsyncVectorEnv also calls the factory once in the process that makes the vector env,
for the spaces, and closes what it gets at once: there the factory returns the spaces alone
(`gymnasium_env.SpacesOnly`), so that process builds no simulator and no renderer it would throw away."""
from __future__ import annotations

import os
import signal
import sys


def env_settings(cfg) -> dict:
    """The `PointCloudTaskEnv` keyword arguments of a run's config: its `env` section and its chunking."""
    e = cfg.env
    return {"points": e.points, "episode_length": e.episode_length, "image_size": e.image_size,
            "success_rule": e.success_rule, "action_repeat": e.action_repeat, "pc_frame": e.pc_frame,
            "n_obs_steps": cfg.horizon.n_obs_steps, "n_action_steps": cfg.horizon.n_action_steps}


class WorkerEnv:
    """A picklable factory of one task's gymnasium environment: in a worker, the environment; in the process
    that made the factory (AsyncVectorEnv's look at the spaces), its spaces only."""

    def __init__(self, task: str, settings: dict):
        self.task, self.settings = task, dict(settings)
        self.home = os.getpid()

    def __call__(self):
        from omp_bench.envs import gymnasium_env, tasks

        if os.getpid() == self.home and tasks.family_of(self.task) != "gym":  # a plugin's spaces need its env
            return gymnasium_env.SpacesOnly(self.task, **self.settings)
        # A worker ignores SIGINT: a terminal's Ctrl-C reaches the whole process group, and the main process
        # alone stops the run (run.stopping) and closes the workers, rather than each printing its traceback.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if "torch" in sys.modules:  # imported by the parent's main module, which spawn imports again here
            sys.modules["torch"].set_num_threads(1)
        return gymnasium_env.make(self.task, **self.settings)
