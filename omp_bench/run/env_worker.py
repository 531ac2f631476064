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
import time
from concurrent.futures import ThreadPoolExecutor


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


def worker_factories(cfg, workers: int) -> list[WorkerEnv]:
    """One environment factory per worker."""
    return [WorkerEnv(cfg.task, env_settings(cfg)) for _ in range(workers)]


def _one_worker(factory: WorkerEnv):
    from gymnasium.vector import AsyncVectorEnv, AutoresetMode

    # Spawned, not forked: forked workers hung at start (the parent's EGL and thread-pool state do not survive a
    # fork). A script that evaluates with workers > 1 therefore needs the usual `if __name__ == "__main__":` guard.
    # Episodes are driven by calls (begin_episode, step_chunk: run/vector_eval.py), never the vector env's reset/step.
    return AsyncVectorEnv([factory], context="spawn", autoreset_mode=AutoresetMode.DISABLED)


def start_workers(cfg, workers: int, device):
    """The worker processes of an evaluation on `workers` > 1 and a resolved `device`: on the CPU, whole episodes with
    a copy of the policy each (run/episode_pool.py); on a GPU, environments only, the policy in the main process
    (run/vector_eval.py). Torch-free, so that reeval can start them before it imports torch."""
    if str(device).split(":")[0] == "cpu":
        from omp_bench.run.episode_pool import EpisodePool

        return EpisodePool(cfg, workers)
    return WorkerPool(cfg, workers)


class WorkerPool:
    """N environment worker processes, each a gymnasium AsyncVectorEnv of one environment: a GPU's evaluation
    workers (start_workers; the CPU's are run/episode_pool.py). They start in the background, together
    (building an AsyncVectorEnv waits for its worker's environment: one after another, the start-ups would add up),
    while the caller goes on; the first use of `envs` waits for them. Their environment gives each worker one
    thread (core/cores.ONE_THREAD)."""

    def __init__(self, cfg, workers: int):
        import multiprocessing

        from omp_bench.core import cores

        before = set(multiprocessing.active_children())
        self._starting = ThreadPoolExecutor(workers)
        with cores.one_thread_children():  # each child reads it as it is spawned, in submit's threads: wait for that
            self._futures = [self._starting.submit(_one_worker, f) for f in worker_factories(cfg, workers)]
            while len(set(multiprocessing.active_children()) - before) < workers and \
                    not any(f.done() for f in self._futures):  # a start that failed: its error comes with `envs`
                time.sleep(0.005)
        self._envs = None

    @property
    def envs(self) -> list:
        if self._envs is None:
            self._envs = [f.result() for f in self._futures]  # a worker that failed to start raises here
            self._starting.shutdown()
        return self._envs

    @property
    def episode_length(self) -> int:
        return self.envs[0].get_attr("episode_length")[0]

    def __len__(self) -> int:
        return len(self._futures)

    @property
    def processes(self) -> list:
        return [p for env in self.envs for p in env.processes]

    def close(self) -> None:
        for future in self._futures:
            try:
                future.result().close()
            except Exception:  # a worker that never started has nothing to close
                pass
        self._starting.shutdown()
