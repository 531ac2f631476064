"""A run's evaluations: their seeds, and the Evaluator that holds the environment(s) and runs the episodes
(run/episode.py) on one environment or on worker processes. Every episode's seed is recorded, so any evaluation
can be replayed exactly."""
from __future__ import annotations

import time

import numpy as np

from omp_bench.core import cores
from omp_bench.envs import tasks
from omp_bench.run import env_worker
from omp_bench.run.episode import run_episode


FRESH_SEED_FLOOR = 2 ** 30  # fresh seeds lie in [2^30, 2^31): above every fixed, re-evaluation and demo seed


def episode_seeds(cfg, n: int, offset: int = 0) -> list[int]:
    """Evaluation seeds of a run: disjoint from the demo seeds (which start at data.demo_seed, near 0)."""
    base = cfg.eval.seed_base + 1000 * cfg.seed + offset
    return [base + i for i in range(n)]


def evaluation_seeds(cfg, epoch: int) -> tuple[list[int], str]:
    """The seeds of the evaluation at `epoch` and the protocol's name (recorded in eval.jsonl).

    'fresh' (eval.fresh_seeds): an independent draw per evaluation, as the references' unseeded resets were, yet
    a pure function of (seed_base, run seed, epoch), so any evaluation can be replayed. 'fixed': the same seeds at
    every evaluation, so epochs are compared on the same initial states."""
    if not cfg.eval.fresh_seeds:
        return episode_seeds(cfg, cfg.eval.episodes), "fixed"
    words = np.random.SeedSequence(cfg.eval.seed_base, spawn_key=(cfg.seed, epoch)).generate_state(cfg.eval.episodes)
    return [FRESH_SEED_FLOOR + int(w) % FRESH_SEED_FLOOR for w in words], "fresh"


class Evaluator:
    """Holds the environment(s) for all of a run's evaluations (building one costs a renderer and a model).
    eval.workers > 1: that many worker processes (`env_worker.start_workers`), with per-episode results equal to one worker's.
    observe_every_step: build every step's observation, not only those the policy reads (the same results, slower:
    for comparisons)."""

    def __init__(self, cfg, device, workers: int | None = None, observe_every_step: bool = False, pool=None):
        """pool: the workers (`env_worker.start_workers`, or an env_worker.WorkerPool) started beforehand: reeval starts them
        before loading torch and the policy."""
        self.cfg = cfg
        self.device = device
        self.observe_every_step = observe_every_step
        self.workers = cores.eval_workers(workers or cfg.eval.workers)
        if self.workers > 1:
            self.env = pool or env_worker.start_workers(cfg, self.workers, device)
        else:
            self.env = tasks.make_env(cfg.task, cfg.env, n_points=cfg.env.points, horizon=cfg.horizon)

    def rollouts(self, policy, seeds: list[int], videos: dict | None = None, label: str = "") -> list[dict]:
        """One dict per episode (seed, success, success_steps, return), in the order of `seeds`; `videos`: the MP4
        path of each index of `seeds` whose episode is recorded (its frames rendered in colour)."""
        from omp_bench.run.episode_pool import EpisodePool
        from omp_bench.run.video import EpisodeRecorder, write_mp4

        videos = videos or {}
        if isinstance(self.env, EpisodePool):  # the workers run the policy and write the videos too
            return self.env.run(policy, seeds, self.observe_every_step, videos, label)
        recorders = {i: EpisodeRecorder(self.env.episode_length, seeds[i], label) for i in videos}
        if self.workers > 1:
            from omp_bench.run import vector_eval

            # the main process shares the cores with its workers: the policy on one thread (core/cores.py)
            with cores.torch_threads(1):
                episodes = vector_eval.run_episodes(self.env, policy, seeds, self.device, self.observe_every_step,
                                                    recorders)
        else:
            episodes = [run_episode(self.env, policy, s, self.device, recorders.get(i), self.observe_every_step)
                        for i, s in enumerate(seeds)]
        for i, recorder in recorders.items():
            write_mp4(recorder.frames, videos[i])
        return episodes

    def evaluate(self, policy, seeds: list[int], videos: int = 0, video_path=None, label: str = "") -> dict:
        """Success over seeded episodes; the first `videos` episodes are also written as MP4 to
        video_path(seed) (their frames are rendered in colour, which costs time: see run/video.py)."""
        was_training = policy.training
        policy.eval()
        t0 = time.time()
        paths = {i: video_path(s) for i, s in enumerate(seeds[:videos])}
        episodes = self.rollouts(policy, seeds, paths, label)
        policy.train(was_training)
        successes = [e["success"] for e in episodes]
        return {"episodes": len(episodes), "successes": float(sum(successes)),
                "success_rate": float(np.mean(successes)) if episodes else 0.0,
                "seeds": [e["seed"] for e in episodes], "per_episode": successes,
                "eval_seconds": round(time.time() - t0, 2), "workers": self.workers,
                **({"videos": [str(p) for p in paths.values()]} if paths else {})}

    def close(self) -> None:
        self.env.close()
