"""Evaluation in parallel against one worker: the same seeded episodes rolled out by one environment in this
process and by N environments on gymnasium's AsyncVectorEnv (`eval.workers`), timed in interleaved rounds, with
the check that both give the same per-episode results (seed, success, success step).

Only wall time is reported: the point of N workers is that the episodes' physics and rendering run in other
processes, which this process's CPU clock does not see."""
from __future__ import annotations

import torch

from omp_bench.bench import interleaved
from omp_bench.bench.profiling import build
from omp_bench.core.config import resolve
from omp_bench.run.evaluate import Evaluator

SEED_BASE = 500  # any fixed seeds: both configurations roll out the same episodes


def label(workers: int) -> str:
    return "1 worker" if workers == 1 else f"{workers} workers"


def compare_eval_workers(method: str, task: str, profile: str, workers: int, episodes: int, episode_length: int,
                         rounds: int) -> tuple[list[interleaved.InterleavedTiming], bool]:
    """(timings with each one's paired ratio to one worker, whether the per-episode results agree)."""
    torch.set_num_threads(1)
    cfg = resolve(method, task, 0, profile, {"env": {"episode_length": episode_length}})
    torch.manual_seed(0)
    policy = build(cfg, "cpu").eval()  # an untrained policy: the cost of an episode does not depend on its skill
    seeds = list(range(SEED_BASE, SEED_BASE + episodes))
    evaluators = {label(w): Evaluator(cfg, "cpu", workers=w) for w in (1, workers)}
    results: dict[str, list[dict]] = {}

    def rollout(name: str):
        return lambda: results.__setitem__(name, evaluators[name].rollouts(policy, seeds))

    try:
        times = interleaved.time_interleaved({name: rollout(name) for name in evaluators}, rounds, warmup=1)
    finally:
        for evaluator in evaluators.values():
            evaluator.close()
    outcome = [[(e["seed"], e["success"], e["success_steps"]) for e in r] for r in results.values()]
    return interleaved.summarise(times, reference=label(1), clocks=("wall",)), outcome[0] == outcome[-1]
