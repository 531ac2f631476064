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


def use(requested: int | None = None) -> int:
    """Set torch's intra-op threads to `requested` (a config's train.threads), else to the cores given; returns it."""
    import torch

    threads = requested or given()
    torch.set_num_threads(threads)
    return threads
