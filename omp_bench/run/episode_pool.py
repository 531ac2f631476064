"""Whole evaluation episodes in worker processes, each with its own copy of the policy: how a run on the CPU
evaluates on N workers (eval.workers > 1).

A worker (spawned, one thread: core/cores.ONE_THREAD) keeps its environment and the last policy it was handed, and
runs `episode.run_episode`, the one-environment evaluator's own code, on each seed it is given, recording and
writing the episode's video itself where asked. So per-episode results equal one worker's exactly, and the main
process only waits: it neither runs the policy nor relays observations. The policy goes to the workers once per
evaluation, as a file (torch.save of the module, in a folder of this pool's, removed afterwards), not once per
episode through the pool's pipe.

On the CPU this beats the policy in the main process (run/vector_eval.py): there the main process's policy calls
and its round trips with the workers were a third of the work on 2 cores, so the whole `reeval --workers 2` took
0.63x one worker's time (docs/results.md). On a GPU the main process's one copy serves every worker, and each
worker would otherwise hold a CUDA context and a copy of the network: there vector_eval stays.
"""
from __future__ import annotations

import multiprocessing
import shutil
import signal
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from omp_bench.core import cores

_env = None  # (key, environment) of this worker
_policy = None  # (file, policy) of this worker


def _init() -> None:
    # a terminal's Ctrl-C reaches the whole process group: the main process alone stops the run and closes the pool
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _environment(cfg):
    """In a worker: the run's environment, built once and kept for the next episode of the same settings."""
    global _env
    from omp_bench.envs import tasks

    key = (cfg.task, repr(cfg.env), repr(cfg.horizon))
    if _env is None or _env[0] != key:
        if _env is not None:
            _env[1].close()
        _env = (key, tasks.make_env(cfg.task, cfg.env, n_points=cfg.env.points, horizon=cfg.horizon))
    return _env[1]


def _warm(cfg) -> None:
    """In a worker, as the pool starts: torch, the environment and FPS's machine code, before the first episode
    needs them."""
    import torch

    from omp_bench.envs import fps

    torch.set_num_threads(1)
    _environment(cfg)
    fps.warm()


def _episode(cfg, policy_file: str, seed: int, observe_every_step: bool, video: str | None, label: str) -> dict:
    """In a worker: one seeded episode of the policy in `policy_file`, its MP4 written to `video` if given."""
    global _policy
    import torch

    from omp_bench.run.episode import run_episode
    from omp_bench.run.video import EpisodeRecorder, write_mp4

    torch.set_num_threads(1)
    if _policy is None or _policy[0] != policy_file:
        _policy = (policy_file, torch.load(policy_file, weights_only=False))  # this pool's own file
    env = _environment(cfg)
    recorder = EpisodeRecorder(env.episode_length, seed, label) if video else None
    result = run_episode(env, _policy[1], seed, "cpu", recorder, observe_every_step)
    if recorder is not None:
        write_mp4(recorder.frames, Path(video))
    return result


class EpisodePool:
    """`workers` spawned processes that run whole episodes, started at once (each imports torch and builds its
    environment while the caller goes on)."""

    def __init__(self, cfg, workers: int):
        self.cfg = cfg
        self.workers = workers
        self._folder = Path(tempfile.mkdtemp(prefix="omp-bench-eval-"))
        self._handed = 0
        with cores.one_thread_children():  # each child reads it when it is spawned: here, one per submit
            self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_init)
            self._warming = [self._pool.submit(_warm, cfg) for _ in range(workers)]

    def wait_ready(self) -> None:
        """Until every worker has started (a worker that could not build its environment raises here)."""
        for warming in self._warming:
            warming.result()

    @property
    def processes(self) -> list:
        return list(self._pool._processes.values())  # the executor's own table of its worker processes

    def run(self, policy, seeds: list[int], observe_every_step: bool = False, videos: dict | None = None,
            label: str = "") -> list[dict]:
        """One dict per episode (seed, success, success_steps, return), in the order of `seeds`; `videos`: the MP4
        path of each index of `seeds` whose episode is recorded."""
        import torch

        videos = videos or {}
        self.wait_ready()
        self._handed += 1
        policy_file = self._folder / f"policy-{self._handed}.pt"
        torch.save(policy, policy_file)
        try:
            futures = [self._pool.submit(_episode, self.cfg, str(policy_file), int(s), observe_every_step,
                                         None if i not in videos else str(videos[i]), label)
                       for i, s in enumerate(seeds)]
            return [f.result() for f in futures]
        finally:
            policy_file.unlink(missing_ok=True)

    def close(self) -> None:
        processes = self.processes  # shutdown forgets them
        self._pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:  # an episode in flight is not waited for
            process.terminate()
        for process in processes:
            process.join(timeout=10)
        shutil.rmtree(self._folder, ignore_errors=True)
