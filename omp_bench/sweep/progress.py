"""Where a sweep stands, read from its run folders' status.json files: the live view of `omp-bench run` and the
table of `omp-bench status` are the same function of the same files.

A run is queued (no status yet), running, done, failed (with its error), stopped (interrupted; a rerun resumes it),
conflict (its folder holds another config; the sweep refused it) or unsubmitted (the scheduler refused its
submission, with the reason; a rerun submits it again). A `running` status left by a worker that no
longer exists (killed, or its machine rebooted) reads as stopped when the worker ran on this host; on another host
the age of its last update tells. The ETA divides the epochs left by the current throughput (the epochs per second
of the running runs since their workers started).
"""
from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console, Group
from rich.markup import escape
from rich.live import Live
from rich.table import Table

from omp_bench.core import rundir
from omp_bench.sweep.executors import slurm_queue

STATES = ("queued", "running", "done", "failed", "stopped", "conflict", rundir.UNSUBMITTED)
STYLE = {"queued": "dim", "running": "cyan", "done": "green", "failed": "red", "stopped": "yellow",
         "conflict": "magenta", rundir.UNSUBMITTED: "red"}
UNFINISHED = ("queued", "running", "stopped", rundir.UNSUBMITTED)  # what the ETA counts as left to train
SHOWN = ("running", "failed", "stopped", "conflict", rundir.UNSUBMITTED)  # the runs listed without --all
MAX_ROWS = 20  # rows of running / failed runs shown; the counts cover the rest
NOT_EVALUATED = "not evaluated"  # a run's success where it has none (eval.enabled false): never "0%" or "-"


@dataclass
class RunState:
    rel: str  # <method>[/<variant>]/<task>/seed<k>, relative to the experiment folder
    state: str
    epoch: int | None = None
    epochs: int | None = None
    last_success: float | None = None
    best_success: float | None = None
    error: str | None = None
    updated: float | None = None  # when status.json last changed
    rate: float | None = None  # epochs per second since the worker started (running runs)
    job: str | None = None  # the Slurm job (array task) that runs it, from RUN/scheduler.json
    log: str | None = None  # that job's output file
    queue: str | None = None  # the job's state in Slurm's queue, with the reason it waits ("PENDING (Priority)")
    evaluated: bool = True  # false: trained with eval.enabled false, so no success rate (never shown as 0%)

    def success_text(self, value: float | None) -> str:
        return NOT_EVALUATED if not self.evaluated else _pct(value)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_state(run_dir: Path, rel: str, epochs: int | None = None, conflict: str | None = None,
               now: float | None = None) -> RunState:
    """One run's state from its folder (`epochs` from the plan fills in a run that has not started)."""
    if conflict:
        return RunState(rel, "conflict", epochs=epochs, error=conflict)
    rs = _read_status(run_dir, rel, epochs, now)
    scheduler = rundir.read_scheduler(run_dir)
    rs.job, rs.log = scheduler.get("job_id"), scheduler.get("stdout")
    return rs


def _read_status(run_dir: Path, rel: str, epochs: int | None, now: float | None) -> RunState:
    path = rundir.status_file(run_dir)
    status = rundir.read_status(run_dir)
    if not status:
        return RunState(rel, "queued", epoch=0, epochs=epochs)
    now = time.time() if now is None else now
    state = status.get("state", "queued")
    pid, host = status.get("pid"), status.get("host")
    if state == "running" and pid and host == socket.gethostname() and not _pid_alive(int(pid)):
        state = "stopped"
    best = status.get("best_success")
    rs = RunState(rel, state if state in STATES else "failed", status.get("epoch"), status.get("epochs", epochs),
                  status.get("last_success"), None if best is None or best < 0 else best, status.get("error"),
                  path.stat().st_mtime if path.exists() else None, evaluated=status.get("evaluated", True))
    started, start_epoch = status.get("started"), status.get("start_epoch", 0)
    if rs.state == "running" and started and rs.epoch is not None and rs.epoch > (start_epoch or 0):
        rs.rate = (rs.epoch - (start_epoch or 0)) / max(1e-6, now - started)
    return rs


def eta_seconds(states: list[RunState]) -> float | None:
    """Epochs left over the running runs' throughput; None while no running run has finished an epoch."""
    rate = sum(s.rate for s in states if s.rate)
    if not rate:
        return None
    left = sum(max(0, (s.epochs or 0) - (s.epoch or 0)) for s in states if s.state in UNFINISHED)
    return left / rate


def counts(states: list[RunState]) -> dict[str, int]:
    out = dict.fromkeys(STATES, 0)
    for s in states:
        out[s.state] += 1
    return out


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0%}"


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(seconds)
    if seconds >= 86400:
        return f"{seconds // 86400}d{seconds % 86400 // 3600:02d}h"
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s"


def render(by_experiment: dict[str, list[RunState]], show_all: bool = False, now: float | None = None) -> Group:
    """The summary (runs per state and the ETA, per experiment) and the running / failed runs in detail."""
    now = time.time() if now is None else now
    summary = Table(title="runs")
    summary.add_column("experiment", no_wrap=True)
    every = [s for states in by_experiment.values() for s in states]
    # unsubmitted is rare: its column only when a run is
    columns = [st for st in STATES if st != rundir.UNSUBMITTED or any(s.state == st for s in every)]
    for st in columns:
        summary.add_column(st, justify="right", style=STYLE[st])
    summary.add_column("total", justify="right")
    summary.add_column("ETA", justify="right", no_wrap=True)
    several = len(by_experiment) > 1
    detail = Table(title="all runs" if show_all else "running, failed and stopped runs")
    jobs = any(s.job for states in by_experiment.values() for s in states)
    for col in ((["experiment"] if several else []) + ["run", "state", "epoch", "last", "best", "updated"]
                + (["slurm job"] if jobs else []) + ["error"]):
        detail.add_column(col, no_wrap=col not in ("error", "slurm job"), overflow="fold")
    shown = hidden = 0
    for exp, states in by_experiment.items():
        c = counts(states)
        unfinished = sum(c[st] for st in UNFINISHED)
        eta = _duration(eta_seconds(states)) if unfinished else "0m00s"
        summary.add_row(exp, *(str(c[st]) for st in columns), str(len(states)), eta)
        for s in states:
            if not show_all and s.state not in SHOWN:
                continue
            if shown >= MAX_ROWS and not show_all:
                hidden += 1
                continue
            shown += 1
            epoch = "-" if s.epoch is None else f"{s.epoch}/{s.epochs if s.epochs is not None else '?'}"
            age = _duration(now - s.updated) + " ago" if s.updated else "-"
            job = [_job_cell(s)] if jobs else []
            error = s.error or ""
            if s.state == "failed" and s.log:
                error += f" (log: {s.log})"
            detail.add_row(*([exp] if several else []), s.rel, f"[{STYLE[s.state]}]{s.state}[/]", epoch,
                           s.success_text(s.last_success), s.success_text(s.best_success), age, *job, escape(error))
    if hidden:
        detail.caption = f"{hidden} more not shown (omp-bench status --all lists every run)"
    queued = [s.queue.split()[0] for states in by_experiment.values() for s in states if s.queue]
    if queued:
        summary.caption = "Slurm queue: " + ", ".join(f"{queued.count(q)} {q.lower()}" for q in sorted(set(queued)))
    return Group(summary, detail) if shown else Group(summary)


def _job_cell(s: RunState) -> str:
    if s.state == rundir.UNSUBMITTED:
        return "not submitted"  # a job named in scheduler.json is an earlier submission's
    return f"{s.job} {s.queue or 'ended'}" if s.job else "-"


def collect(results: Path, experiment: str | None = None) -> dict[str, list[RunState]]:
    """experiment -> its runs' states: the runs its sweep.json planned (so queued ones count) and any other run
    folder in it (e.g. runs made by `omp-bench train --out`)."""
    from omp_bench.core import preflight
    from omp_bench.core.errors import UserError

    results = preflight.existing_folder(results, "results folder")
    found = sorted(p.name for p in results.iterdir() if p.is_dir())
    if experiment and experiment not in found:
        raise UserError(f"unknown experiment {experiment!r} in {results}; found: {', '.join(found) or 'none'}")
    now = time.time()
    out: dict[str, list[RunState]] = {}
    for exp in [experiment] if experiment else found:
        exp_dir = results / exp
        planned = rundir.read_ledger(exp_dir).get("runs", {})
        states = {rel: read_state(exp_dir / rel, rel, e.get("epochs"), e.get("conflict"), now)
                  for rel, e in planned.items()}
        for key, run_dir in rundir.find_runs(exp_dir):
            if key.rel not in states:
                states[key.rel] = read_state(run_dir, key.rel, now=now)
        if states:
            out[exp] = [states[k] for k in sorted(states)]
    _add_queue([s for states in out.values() for s in states])
    return out


def _add_queue(states: list[RunState]) -> None:
    """Each run's job state in Slurm's queue (one squeue call for them all); a job no longer queued stays None."""
    queue = slurm_queue([s.job for s in states if s.job])
    for s in states:
        if s.job in queue:
            state, reason = queue[s.job]
            s.queue = f"{state} ({reason})" if reason else state


class LiveProgress:
    """The live table while a sweep executes: the launcher's callback (omp_bench.sweep.launcher.Callback).
    Re-reads the status of the runs that are running or just ended (the others cannot change), a few times a
    second at most. Without a terminal (a log file, CI) it prints one line per ended run instead of redrawing,
    and a line on where the sweep stands every HEARTBEAT_S seconds."""

    HEARTBEAT_S = 60.0

    def __init__(self, experiment: str, console: Console | None = None):
        self.experiment = experiment
        self.console = console or Console()
        self.runs: dict[Path, tuple[str, int | None]] = {}  # run_dir -> (rel, planned epochs), every run
        self.states: dict[Path, RunState] = {}
        self.todo = 0  # the runs this sweep executes
        self.live = None
        self.ended = 0
        self.last_line = time.time()

    def on_sweep_start(self, runs, todo, conflicts: dict[str, str]) -> None:
        self.runs = {r.dir: (r.rel, r.epochs) for r in runs}
        self.todo = len(todo)
        self.states = {r.dir: read_state(r.dir, r.rel, r.epochs, conflicts.get(r.rel)) for r in runs}
        for r in todo:  # a failed or stopped run about to be retried waits in the queue
            self.states[r.dir].state, self.states[r.dir].error = "queued", None
        self.last_line = time.time()
        if self.console.is_terminal:
            self.live = Live(self._renderable(), console=self.console, refresh_per_second=2, transient=False)
            self.live.__enter__()

    def on_sweep_end(self) -> None:
        if self.live is not None:
            self.live.update(self._renderable())
            self.live.__exit__(None, None, None)
            self.live = None

    def _renderable(self) -> Group:
        return render({self.experiment: list(self.states.values())})

    def on_poll(self, active: set[Path], ended: list[Path] = ()) -> None:
        for d in set(active) | set(ended):
            if d in self.runs:
                rel, epochs = self.runs[d]
                self.states[d] = read_state(d, rel, epochs)
                if d in active and self.states[d].state == "queued":
                    self.states[d].state = "running"  # started, still importing
        for d in ended:
            self.ended += 1
            if self.live is None and d in self.states:
                s = self.states[d]
                extra = f" ({s.error})" if s.error else f" (best {_pct(s.best_success)})" if s.evaluated \
                    else f" ({NOT_EVALUATED})"
                self.console.print(f"[{self.ended}/{self.todo}] {s.state} {s.rel}{extra}", highlight=False,
                                   soft_wrap=True, markup=False)  # one line per event in a log: never wrapped
                self.last_line = time.time()
        if self.live is not None:
            self.live.update(self._renderable())
        elif time.time() - self.last_line >= self.HEARTBEAT_S:
            self.console.print(self.heartbeat(), highlight=False, soft_wrap=True, markup=False)
            self.last_line = time.time()

    def heartbeat(self) -> str:
        """One plain line on where the sweep stands, for a log that has no live table."""
        states = list(self.states.values())
        c = counts(states)
        running = [s for s in states if s.state == "running"]
        shown = ", ".join(f"{s.rel} {s.epoch or 0}/{s.epochs if s.epochs is not None else '?'}"
                          for s in running[:3]) + (" ..." if len(running) > 3 else "")
        return (f"{time.strftime('%H:%M:%S')} {self.ended}/{self.todo} ended ({c['done']} done, {c['failed']} "
                f"failed); {len(running)} running{': ' + shown if shown else ''}; ETA "
                f"{_duration(eta_seconds(states))}")

    def snapshot(self) -> list[RunState]:
        return list(self.states.values())
