"""What an evaluation worker pays before its first step, and what the process that makes the vector env pays for
its spaces, each before and after run/env_worker.py: every configuration a fresh interpreter, timed in interleaved
rounds (wall, and the child's CPU from the kernel's accounting, which other processes' load does not inflate).

Before, a worker unpickled a factory defined in run/vector_eval and so imported torch; the emulation is that import
ahead of the same factory, the only difference. Before, the parent built the whole environment (simulator and
renderer) for AsyncVectorEnv to read its spaces; now `gymnasium_env.SpacesOnly`."""
from __future__ import annotations

import pickle
import sys

from omp_bench.bench import interleaved
from omp_bench.core.config import resolve
from omp_bench.run.env_worker import worker_factories

WORKER = """
import pickle, sys
{before}
factory = pickle.loads(bytes.fromhex(sys.argv[1]))
env = factory()  # another process than the one that made the factory: the worker's real environment
env.reset(seed=1)
env.step(env.action_space.sample())
env.close()
"""
SPACES = """
import os, pickle, sys
factory = pickle.loads(bytes.fromhex(sys.argv[1]))
factory.home = os.getpid()  # as in the process that made it: what AsyncVectorEnv builds there for the spaces
factory().close()
"""
SPACES_BEFORE = """
import gymnasium, pickle, sys
from omp_bench.envs import gymnasium_env
factory = pickle.loads(bytes.fromhex(sys.argv[1]))
gymnasium_env.make(factory.task, **factory.settings).close()
"""
PAIRS = {"worker to its first step": ("worker, before (imports torch)", "worker"),
         "the vector env's spaces in its parent": ("spaces, before (a whole environment)", "spaces")}


def commands(task: str, profile: str) -> dict[str, list[str]]:
    cfg = resolve("omp-dde", task, 0, profile)
    factory = pickle.dumps(worker_factories(cfg, 1)[0]).hex()  # with the run's env settings and chunking
    code = {"worker, before (imports torch)": WORKER.format(before="import torch"),
            "worker": WORKER.format(before=""),
            "spaces, before (a whole environment)": SPACES_BEFORE, "spaces": SPACES}
    return {name: [sys.executable, "-c", text, factory] for name, text in code.items()}


def compare_startup(task: str, profile: str, rounds: int) -> list[dict]:
    """Rows (what, configuration, clock, median, interval, paired ratio to its 'before')."""
    times = interleaved.time_commands(commands(task, profile), rounds, warmup=1)
    rows = []
    for what, (before, after) in PAIRS.items():
        pair = {clock: {n: times[clock][n] for n in (before, after)} for clock in times}
        for r in interleaved.summarise(pair, reference=before):
            rows.append({"what": what, **r.__dict__})
    return rows


COLUMNS = [("what", "start-up")] + interleaved.COLUMNS
