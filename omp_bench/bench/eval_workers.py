"""Evaluation as it was against what it is now: the same seeded episodes rolled out by one environment observing
every step (omp-bench before run/window.py), by one observing only what the policy reads, and by N environments on
gymnasium's AsyncVectorEnv (`eval.workers`), timed in interleaved rounds, with the check that all give the same
per-episode results (seed, success, success step; the two one-process paths also the same return, exactly).

Only wall time is reported: the point of N workers is that the episodes' physics and rendering run in other
processes, which this process's CPU clock does not see."""
from __future__ import annotations

import torch

from omp_bench.bench import interleaved
from omp_bench.bench.profiling import build
from omp_bench.core.config import resolve
from omp_bench.run.evaluate import Evaluator

SEED_BASE = 500  # any fixed seeds: every configuration rolls out the same episodes
EVERY_STEP = "1 worker, every step"  # the reference: today's evaluator with observe_every_step


def label(workers: int) -> str:
    return "1 worker" if workers == 1 else f"{workers} workers"


def configurations(workers: int) -> dict[str, tuple[int, bool]]:
    """{name: (workers, observe every step)}, the reference first."""
    return {EVERY_STEP: (1, True), label(1): (1, False), label(workers): (workers, False)}


def compare_eval_workers(method: str, task: str, profile: str, workers: int, episodes: int, episode_length: int,
                         rounds: int) -> tuple[list[interleaved.InterleavedTiming], bool]:
    """(timings with each one's paired ratio to one worker observing every step, whether the per-episode results
    agree)."""
    torch.set_num_threads(1)
    cfg = resolve(method, task, 0, profile, {"env": {"episode_length": episode_length}})
    torch.manual_seed(0)
    policy = build(cfg, "cpu").eval()  # an untrained policy: the cost of an episode does not depend on its skill
    seeds = list(range(SEED_BASE, SEED_BASE + episodes))
    configs = configurations(workers)
    evaluators = {n: Evaluator(cfg, "cpu", workers=n) for n in {w for w, _ in configs.values()}}  # one env each
    results: dict[str, list[dict]] = {}

    def rollout(name: str):
        n, every_step = configs[name]

        def call():
            evaluators[n].observe_every_step = every_step
            results[name] = evaluators[n].rollouts(policy, seeds)
        return call

    try:
        times = interleaved.time_interleaved({name: rollout(name) for name in configs}, rounds, warmup=1)
    finally:
        for evaluator in evaluators.values():
            evaluator.close()
    outcome = {name: [(e["seed"], e["success"], e["success_steps"]) for e in r] for name, r in results.items()}
    same = len({tuple(o) for o in outcome.values()}) == 1 and results[EVERY_STEP] == results[label(1)]
    return interleaved.summarise(times, reference=EVERY_STEP, clocks=("wall",)), same
