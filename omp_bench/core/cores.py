"""How many CPU cores a run is given, and the torch threads it then uses: one place for the whole thread policy.

A training process uses the cores it is given, not one thread while the rest idle (the quick OMP-DDE step at batch
64: 178 ms on one thread, 126 ms on two, a 2-core CPU). What it is given:
- locally, this machine's cores (os.sched_getaffinity: a taskset or cgroup narrows it) divided by the runs the
  sweep keeps in flight (`--workers`); the local executor passes each worker its share in $OMP_BENCH_CORES;
- on Slurm, `--cpus` (the job's SLURM_CPUS_PER_TASK); on Ray, `--cpus` (what each task asks the cluster for).
$OMP_BENCH_CORES set by hand wins over all of these (the test suite sets 1: its processes share two cores), and a
config's explicit `train.threads` wins over the cores given. Processes that share cores with others (evaluation
environment workers, demo-generation workers, the tests) keep one thread each; demo generation runs as many such
workers as the cores given (data/demo_pool.py).
The count a run trained with is environment.json's `torch_threads` (core/stack.py reads it back from torch).
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

CORES_ENV = "OMP_BENCH_CORES"


def machine() -> int:
    """The cores this process may run on (its CPU affinity; os.cpu_count where affinity is not available)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # macOS has no sched_getaffinity
        return os.cpu_count() or 1


def given() -> int:
    """The cores this process was given: $OMP_BENCH_CORES where set (a bad value is ignored: a number of threads
    is no reason to fail a run), else the whole machine."""
    value = os.environ.get(CORES_ENV, "").strip()
    if value.isdigit() and int(value) >= 1:
        return int(value)
    return machine()


def share(runs_in_flight: int) -> int:
    """Each of `runs_in_flight` local runs' share of the cores this process was given (at least one)."""
    return max(1, given() // max(1, runs_in_flight))


def eval_workers(setting) -> int:
    """eval.workers as a number: 'auto' is the cores this process was given (the environments fill them, while the
    run's own process, which runs the policy between their steps, drops to one thread: `torch_threads`)."""
    return given() if setting == "auto" else int(setting)


def use(requested: int | None = None) -> int:
    """Set torch's intra-op threads to `requested` (a config's train.threads), else to the cores given; returns it."""
    import torch

    threads = requested or given()
    torch.set_num_threads(threads)
    return threads


# A process that shares the cores with others (an evaluation or demo-generation worker) runs on one thread: BLAS and
# OpenMP pools of one (the point-cloud transforms' matmuls would otherwise start a thread per core in every worker),
# and Mesa's software renderer drawing on the process's own thread (LP_NUM_THREADS=0; by default llvmpipe starts a
# thread per core, and two workers' render threads then fought over two cores: the whole reeval on 2 workers, 28.9 s
# with them, 23.5 s with one thread everywhere, docs/results.md).
ONE_THREAD = {**{name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
              "LP_NUM_THREADS": "0"}


@contextmanager
def one_thread_children() -> Iterator[None]:
    """os.environ with ONE_THREAD while a pool spawns its workers (a spawned child reads it when it starts, before
    numpy loads its BLAS or Mesa its renderer); the parent's own settings come back afterwards."""
    saved = {k: os.environ.get(k) for k in ONE_THREAD}
    os.environ.update(ONE_THREAD)
    try:
        yield
    finally:
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op threads set to n for the block, then back: the evaluation's main process runs the policy on
    one thread while its environment workers fill the cores (two OpenMP threads spin-waiting between policy calls
    took a core from the workers: 55 s of CPU for the 35 s whole reeval on one worker, 34 s with one thread)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
