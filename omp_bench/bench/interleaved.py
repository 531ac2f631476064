"""Side-by-side timing on a shared, noisy machine: configurations timed in interleaved rounds, each round one call
of every configuration in a rotated order, so that a load spike from another process falls on all of them alike.
Reported: the median over rounds with a bootstrap interval (scipy), and each configuration's median per-round
ratio to a reference one (paired within a round, so the machine's drift cancels).

Both wall time and the process's CPU time are kept: with one torch thread and other processes competing for the
cores, wall time counts the waits for a core, CPU time does not (it still feels cache and memory-bandwidth
contention). On an idle machine the two agree; on CUDA only wall time (synchronised) means anything."""
from __future__ import annotations

import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np


@dataclass
class InterleavedTiming:
    name: str
    clock: str  # wall | cpu
    median_s: float
    low_s: float  # 95% bootstrap interval of the median
    high_s: float
    rounds: int
    ratio: float | None = None  # median over rounds of (this / reference), paired within a round
    ratio_low: float | None = None
    ratio_high: float | None = None


# the Markdown columns of a summary (profiling.markdown)
COLUMNS = [("name", "configuration"), ("clock", "clock"), ("median_s", "median (s)"), ("low_s", "95% low"), ("high_s", "95% high"),
           ("ratio", "paired ratio"), ("ratio_low", "ratio low"), ("ratio_high", "ratio high"), ("rounds", "rounds")]


def median_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """The median and a percentile-bootstrap interval of it (scipy.stats.bootstrap; the range when n < 3)."""
    v = np.asarray(values, dtype=float)
    med = float(np.median(v))
    if len(v) < 3 or np.ptp(v) == 0:
        return med, float(v.min()), float(v.max())
    from scipy.stats import bootstrap

    res = bootstrap((v,), np.median, confidence_level=confidence, method="percentile", n_resamples=2000,
                    random_state=0)
    return med, float(res.confidence_interval.low), float(res.confidence_interval.high)


def time_interleaved(calls: dict[str, Callable[[], None]], rounds: int, warmup: int = 1,
                     before: Callable[[str, int], None] | None = None,
                     sync: Callable[[], None] = lambda: None,
                     cpu_clock: Callable[[], float] = time.process_time) -> dict[str, dict[str, np.ndarray]]:
    """{clock: {configuration: seconds per call}} for clocks wall and cpu, `rounds` interleaved rounds after
    `warmup` untimed ones. `before(name, round)` runs untimed before each call (e.g. to seed the RNG so every
    configuration sees the same draws in a round); `sync` brackets each timed call (CUDA synchronisation);
    `cpu_clock` is this process's CPU time unless a call's work runs in child processes (with_children)."""
    names = list(calls)
    out = {clock: {n: np.empty(rounds) for n in names} for clock in ("wall", "cpu")}
    for r in range(-warmup, rounds):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:  # rotated: no configuration always runs first
            if before is not None:
                before(name, r)
            sync()
            t0, c0 = time.perf_counter(), cpu_clock()
            calls[name]()
            sync()
            if r >= 0:
                out["wall"][name][r] = time.perf_counter() - t0
                out["cpu"][name][r] = cpu_clock() - c0
    return out


def with_children() -> float:
    """CPU seconds of this process and of its children that have ended (os.times): the CPU clock of a call whose
    work runs in worker processes it starts and joins."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def child_cpu() -> float:
    """CPU seconds of this process's ended (waited-for) children and theirs, without this process's own
    (with_children counts both): the CPU clock of a command run in a fresh process."""
    t = os.times()
    return t.children_user + t.children_system


def time_commands(commands: dict[str, list[str] | Callable[[int], list[str]]], rounds: int, warmup: int = 1,
                  timeout: float = 900, env: dict | None = None,
                  cwd: Path | str | None = None) -> dict[str, dict[str, np.ndarray]]:
    """time_interleaved of whole commands, each a fresh process: {clock: {name: seconds}}, its cpu clock the
    child's own CPU time (and its children's: an evaluation's workers), not this process's. A command may be a
    function of the round (negative for a warm-up one), for a command that writes somewhere new each round. `cwd`:
    the folder every command starts in (default: this process's). A command that fails raises RuntimeError with
    the last line it printed."""
    cpu = {name: np.empty(rounds) for name in commands}
    at = [0]

    def command(name: str) -> Callable[[], None]:
        def run() -> None:
            argv = commands[name](at[0]) if callable(commands[name]) else commands[name]
            c0 = child_cpu()
            res = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)
            if res.returncode != 0:
                last = (res.stderr.strip().splitlines() or [f"exit status {res.returncode}"])[-1]
                raise RuntimeError(f"{name}: {' '.join(argv)}: {last}")
            if at[0] >= 0:
                cpu[name][at[0]] = child_cpu() - c0
        return run

    times = time_interleaved({name: command(name) for name in commands}, rounds, warmup,
                             before=lambda name, r: at.__setitem__(0, r))
    times["cpu"] = cpu
    return times


def summarise(times: dict[str, dict[str, np.ndarray]], reference: str | None = None,
              clocks: tuple[str, ...] = ("wall", "cpu")) -> list[InterleavedTiming]:
    rows = []
    for clock in clocks:
        for name, t in times[clock].items():
            row = InterleavedTiming(name, clock, *median_interval(t), rounds=len(t))
            if reference is not None:
                row.ratio, row.ratio_low, row.ratio_high = paired_ratio(times[clock], name, reference)
            rows.append(row)
    return rows


def paired_ratio(times: dict[str, np.ndarray], name: str, reference: str) -> tuple[float, float, float]:
    """The median over rounds of name's time / reference's time in the same round, with its bootstrap interval."""
    return median_interval(times[name] / times[reference])


def clocks_for(device) -> tuple[str, ...]:
    """CUDA: synchronised wall time only. CPU: wall and CPU time (the latter robust to a shared machine's load)."""
    return ("wall",) if str(device).startswith("cuda") else ("wall", "cpu")


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, recorded with every timing (the machine may be shared)."""
    return " / ".join(f"{v:.2f}" for v in os.getloadavg())


class LoadSpan:
    """The load averages when a measurement starts; `text()` adds those at its end (every bench report says both)."""

    def __init__(self):
        self.before = load_average()

    def text(self) -> str:
        return f"{self.before} before, {load_average()} after"
