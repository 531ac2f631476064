"""Expert episodes rolled out in parallel processes, one thread each, for one dataset or several (a sweep makes its
datasets before its jobs): the episodes of every dataset share one pool, so two cores stay busy on one task too.

Each episode is a function of its seed alone (the environments reset from the seed: envs/metaworld.py, adroit.py),
and demos.Acceptance judges the seeds in order whatever order they finish in, so a dataset is the one the serial
build makes (the same content hash: tests/data/test_demos.py). A worker keeps its last environment (demos.Recorder), so
a worker rolling out one task's episodes builds it once.
"""
from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable

from omp_bench.core import cores

# demos imports this module to run its pools, so this one does not import demos back (tests/test_imports.py holds
# the package free of cycles): the caller hands over its Recorder class, which a spawned worker unpickles by name.
# Each worker runs on one thread (core/cores.ONE_THREAD): the processes already fill the cores.

_recorder = None  # (DemoSettings, demos.Recorder) of this worker's last episode


def _episode(recorder_class: type, settings, seed: int):
    """In a worker: one expert episode of `settings` (a demos.DemoSettings) from `seed` (None if it fails the
    filter), by a recorder_class (demos.Recorder) kept for the next episode of the same settings."""
    global _recorder
    if _recorder is None or _recorder[0] != settings:
        if _recorder is not None:
            _recorder[1].close()
        _recorder = (settings, recorder_class(settings))
    return _recorder[1].episode(seed)


def roll_out(accepts: list, workers: int, recorder_class: type,
             on_done: Callable | None = None, on_episode: Callable | None = None) -> None:
    """Roll out episodes for every dataset in `accepts` (demos.Acceptance) on `workers` processes, each episode
    recorded by a `recorder_class` (demos.Recorder), until each dataset has its episodes.
    The earlier datasets' seeds go first, so they finish (and `on_done` writes them) while later ones still run.
    A dataset whose expert fails too often raises its UserError here; the datasets already done stay done."""
    workers = max(1, min(workers, sum(a.wanted for a in accepts)))
    # spawn, not fork: a forked child of a process that already holds torch/OpenMP threads or an EGL
    # context can deadlock (seen with the test runner after rendering tests)
    with cores.one_thread_children(), ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        in_flight: dict = {}

        def fill() -> None:
            while len(in_flight) < workers:
                accept = next((a for a in accepts if a.wants_more()), None)
                if accept is None:
                    return
                seed = accept.issue()
                in_flight[pool.submit(_episode, recorder_class, accept.settings, seed)] = (accept, seed)

        fill()
        try:
            while in_flight:
                finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for future in finished:
                    accept, seed = in_flight.pop(future)
                    was_done = accept.done
                    accepted = accept.add(seed, future.result())  # a worker's exception is raised here
                    if accepted and on_episode is not None:
                        on_episode(accept, accepted)
                    if accept.done and not was_done and on_done is not None:
                        on_done(accept)
                fill()
        finally:
            for future in in_flight:
                future.cancel()
