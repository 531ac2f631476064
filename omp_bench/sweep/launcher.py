"""Launching a planned sweep: hand the runs left to an executor, wait for them, record how each ended.

The launcher knows run folders, an executor (omp_bench.sweep.executors), the handles it returns
(omp_bench.sweep.handles) and the worker's outcome (omp_bench.run.worker.outcome); not how runs are planned, nor
how they are shown. It alone keeps to `--workers`: it submits a run when another's handle is done (all at once
to a backend that throttles them itself, Slurm's job array). Whoever watches passes a callback (the CLI passes
the live view, omp_bench.sweep.progress.LiveProgress), in the manner of Hydra's Callback:
`on_sweep_start(runs, todo, conflicts)`, `on_poll(active, ended)`, `on_sweep_end()`.
"""
from __future__ import annotations

import signal
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from omp_bench.core import rundir
from omp_bench.core.errors import UserError
from omp_bench.run import worker
from omp_bench.sweep import sweeper
from omp_bench.sweep.handles import RunHandle, cancel_all
from omp_bench.sweep.sweeper import PlannedRun, SweepSpec


@dataclass
class Summary:
    experiment: str
    planned: int
    skipped: int = 0
    states: dict[str, str] = field(default_factory=dict)  # rel -> final state of the runs executed now
    errors: dict[str, str] = field(default_factory=dict)  # rel -> error (failed and refused runs)
    conflicts: dict[str, str] = field(default_factory=dict)
    job_ids: list[str] = field(default_factory=list)  # the backend's jobs, when the sweep did not wait for them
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


class InFlight:
    """The runs of one launch on one executor: those not yet submitted, the handles of those submitted and not
    seen to end, and every run seen running (a stop records those as stopped)."""

    def __init__(self, executor, run_dirs: list[Path]):
        self.executor = executor
        self.waiting = deque(run_dirs)
        self.live: list[RunHandle] = []
        self.started: set[Path] = set()

    def __bool__(self) -> bool:
        return bool(self.waiting or self.live)

    def top_up(self) -> None:
        """Submit waiting runs until `max_in_flight` are live: the one place the sweep keeps to --workers."""
        limit = self.executor.max_in_flight
        room = len(self.waiting) if limit is None else max(0, limit - len(self.live))
        batch = [self.waiting.popleft() for _ in range(min(room, len(self.waiting)))]
        if not batch:
            return
        submitting(batch)
        try:
            handles = self.executor.submit(batch)
        except UserError as exc:  # the backend refused (sbatch: a bad partition, option or resource request)
            unsubmitted = batch + list(self.waiting)
            self.waiting.clear()
            record_unsubmitted(unsubmitted, str(exc))
            raise UserError(f"{exc}; {len(unsubmitted)} runs left unsubmitted (the same command submits them "
                            f"again)") from None
        self.live += handles

    def reap(self) -> list[RunHandle]:
        """The handles that ended since the last call; they leave `live`."""
        ended = [h for h in self.live if h.done()]
        self.live = [h for h in self.live if h not in ended]
        return ended

    def running(self) -> set[Path]:
        now = {h.run_dir for h in self.live if h.running()}
        self.started |= now
        return now

    def stop(self) -> dict[Path, int | None]:
        """Cancel every live run (the workers record `stopped`), drop the waiting ones; the exit code of each run
        that was started."""
        self.waiting.clear()
        cancel_all(self.live)
        stopped = {h.run_dir: h.exit_code() for h in self.live if h.run_dir in self.started}
        self.live = []
        return stopped


def submitting(run_dirs: list[Path]) -> None:
    """A run left `unsubmitted` by an earlier refusal is about to be submitted again: it waits in the queue now.
    Written before the backend starts it, so it can not overwrite what its worker writes."""
    for run_dir in run_dirs:
        if rundir.read_status(run_dir).get("state") == rundir.UNSUBMITTED:
            rundir.write_status(run_dir, state="queued", error=None)


def record_unsubmitted(run_dirs: list[Path], reason: str) -> None:
    """A submission the backend refused: each run says so in its status.json, with the reason (not `queued`: no
    queue holds it), and the same command submits it again. A run whose folder a worker holds (an earlier
    submission's job) is left to that worker."""
    for run_dir in run_dirs:
        lock = rundir.try_lock(run_dir)
        if lock is None:
            continue
        try:
            rundir.record_outcome(run_dir, state=rundir.UNSUBMITTED, error=reason, refused=time.time())
        finally:
            lock.close()


def drive(flight: InFlight, callback: Callback, states: dict[Path, str]) -> None:
    """Submit, wait, record: until every run of `flight` ended. Each ended run's state goes to `states`, read
    from its worker's exit code by worker.outcome."""
    while flight:
        ended = flight.reap()
        flight.top_up()  # a run that ended frees its place now, not one poll later
        for handle in ended:
            states[handle.run_dir] = worker.outcome(handle.run_dir, handle.exit_code())
        callback.on_poll(flight.running(), [h.run_dir for h in ended])
        if flight:
            time.sleep(flight.executor.poll_interval)


def stop(flight: InFlight, states: dict[Path, str]) -> None:
    """Ctrl-C: cancel what runs, and record each started run that has no state yet."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not orphan the workers
    try:
        stopped = flight.stop()
    finally:
        signal.signal(signal.SIGINT, previous)
    for run_dir, code in stopped.items():
        states.setdefault(run_dir, worker.outcome(run_dir, code, stopping=True))


def execute(runs: list[PlannedRun], spec: SweepSpec, executor, callback: Callback | None = None,
            wait: bool = True) -> Summary:
    """Run what is left of the plan on `executor`; returns what happened. Without `wait` every run is submitted
    at once and left to the backend (Slurm's --no-wait). On KeyboardInterrupt the started runs are stopped (they
    record `stopped` and resume on the next call)."""
    t0 = time.time()
    callback = callback or Callback()
    prepared = sweeper.prepare(runs, spec)
    summary = Summary(spec.experiment_name(), len(runs), prepared.skipped, conflicts=prepared.conflicts)
    by_dir = {run.dir: run for run in prepared.todo}
    if prepared.todo and getattr(executor, "prepares_datasets", False):
        sweeper.prepare_datasets(prepared.todo, callback.console)
    flight = InFlight(executor, list(by_dir))
    states: dict[Path, str] = {}
    try:
        if not wait:
            return _submit_and_leave(flight, summary)
        callback.on_sweep_start(runs, prepared.todo, prepared.conflicts)
        try:
            drive(flight, callback, states)
        finally:
            callback.on_sweep_end()
    except KeyboardInterrupt:
        stop(flight, states)
        raise
    finally:
        executor.close()
    summary.states.update({by_dir[d].rel: state for d, state in states.items()})
    for run in prepared.todo:
        if summary.states.get(run.rel) != "done":
            summary.errors[run.rel] = rundir.read_status(run.dir).get("error") or summary.states.get(run.rel, "")
    summary.seconds = time.time() - t0
    return summary


def _submit_and_leave(flight: InFlight, summary: Summary) -> Summary:
    """--no-wait: submit every run and return. Only for a backend that throttles the runs itself (a Slurm array):
    elsewhere the launcher submits each run as another ends, and it would not be there to."""
    if flight.executor.max_in_flight is not None:
        raise ValueError(f"{type(flight.executor).__name__} cannot be left to run: it starts what it is given")
    flight.top_up()
    summary.job_ids = [h.job_id for h in flight.live]
    return summary
