"""Launching a planned sweep: hand the runs left to an executor, wait for them, record how each ended.

The launcher knows run folders, an executor (omp_bench.sweep.executors) and the worker's outcome
(omp_bench.run.worker.outcome); not how runs are planned, nor how they are shown. Whoever watches passes a
callback (the CLI passes the live view, omp_bench.sweep.progress.LiveProgress), in the manner of Hydra's
Callback: `on_sweep_start(runs, todo, conflicts)`, `on_poll(active, ended)`, `on_sweep_end()`.
"""
from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from omp_bench.core import rundir
from omp_bench.run import worker
from omp_bench.sweep import sweeper
from omp_bench.sweep.sweeper import PlannedRun, SweepSpec


@dataclass
class Summary:
    experiment: str
    planned: int
    skipped: int = 0
    states: dict[str, str] = field(default_factory=dict)  # rel -> final state of the runs executed now
    errors: dict[str, str] = field(default_factory=dict)  # rel -> error (failed and refused runs)
    conflicts: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def count(self, state: str) -> int:
        return sum(1 for s in self.states.values() if s == state)

    @property
    def ok(self) -> bool:
        return not self.conflicts and all(s == "done" for s in self.states.values())


class Callback:
    """What a sweep tells whoever watches it. Every hook is optional; this base does nothing."""

    console = None  # where the steps before submitting (datasets for a cluster) print; None: silently

    def on_sweep_start(self, runs: list[PlannedRun], todo: list[PlannedRun], conflicts: dict[str, str]) -> None:
        """The plan (every run), the runs about to execute, and the refused ones (rel -> why)."""

    def on_poll(self, active: set[Path], ended: list[Path]) -> None:
        """After each poll: the run folders running now and those that ended since the last poll."""

    def on_sweep_end(self) -> None:
        """The sweep ended (all runs finished, or it was stopped)."""


def execute(runs: list[PlannedRun], spec: SweepSpec, executor, callback: Callback | None = None,
            wait: bool = True) -> Summary:
    """Run what is left of the plan on `executor`; returns what happened. On KeyboardInterrupt the started runs
    are stopped (they record `stopped` and resume on the next call)."""
    t0 = time.time()
    callback = callback or Callback()
    prepared = sweeper.prepare(runs, spec)
    summary = Summary(spec.experiment_name(), len(runs), prepared.skipped, conflicts=prepared.conflicts)
    by_dir = {run.dir: run for run in prepared.todo}
    started: set[Path] = set()
    if prepared.todo and getattr(executor, "prepares_datasets", False):
        sweeper.prepare_datasets(prepared.todo, callback.console)
    try:
        executor.submit(list(by_dir))
        if not wait:
            return summary
        callback.on_sweep_start(runs, prepared.todo, prepared.conflicts)
        pending = set(by_dir)
        try:
            while pending:
                ended = executor.poll()
                started |= executor.active()
                for run_dir, code in ended:
                    summary.states[by_dir[run_dir].rel] = worker.outcome(run_dir, code)
                    pending.discard(run_dir)
                callback.on_poll(executor.active(), [d for d, _ in ended])
                if pending:
                    time.sleep(executor.poll_interval)
        finally:
            callback.on_sweep_end()
    except KeyboardInterrupt:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not orphan the workers
        try:
            executor.stop()
        finally:
            signal.signal(signal.SIGINT, previous)
        for run_dir in started:
            if by_dir[run_dir].rel not in summary.states:
                summary.states[by_dir[run_dir].rel] = worker.outcome(run_dir, None, stopping=True)
        raise
    finally:
        executor.close()
    for run in prepared.todo:
        if summary.states.get(run.rel) != "done":
            summary.errors[run.rel] = rundir.read_status(run.dir).get("error") or summary.states.get(run.rel, "")
    summary.seconds = time.time() - t0
    return summary
