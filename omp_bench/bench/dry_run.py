"""What planning a sweep costs: `omp-bench run --suite paper --methods all --seeds 0,10,20 --dry-run`, in a fresh
interpreter as a user types it, timed over rounds after one untimed run (the first plan after a code change
resolves every configuration, which imports torch, and memoises it). Wall and CPU time of the child process
(its CPU from the kernel's accounting of children, so other processes' load does not count).

The goal (a speed target, so here and not in a unit test; tests/sweep/test_sweep.py checks that the plan imports
no torch or simulator): the paper's 666 runs planned in under 2 s of CPU."""
from __future__ import annotations

import re
import subprocess
import tempfile
import time
from pathlib import Path

from omp_bench.bench import interleaved
from omp_bench.core.errors import UserError
from omp_bench.core.imports import own_module_command

GOAL_CPU_S = 2.0


def dry_run_once(args: list[str], results: Path) -> tuple[float, float, str]:
    """(wall s, CPU s, stdout) of one `omp-bench run ARGS --dry-run` in a fresh interpreter."""
    c0, t0 = interleaved.child_cpu(), time.perf_counter()
    res = subprocess.run([*own_module_command("omp_bench.cli"), "run", *args, "--dry-run", "--results",
                          str(results)], capture_output=True, text=True, timeout=600)
    wall, cpu = time.perf_counter() - t0, interleaved.child_cpu() - c0
    if res.returncode != 0:  # the run's own one-line refusal of a bad option (an unknown method, a bad seed list)
        lines = res.stderr.strip().splitlines() or [f"exit status {res.returncode}"]
        raise UserError(f"omp-bench run {' '.join(args)} --dry-run: {lines[-1]}")
    return wall, cpu, res.stdout


def time_dry_run(args: list[str], rounds: int) -> tuple[list[dict], str]:
    """Rows (clock, median, 95% interval, goal) over `rounds` timed dry runs, and the last run's output."""
    with tempfile.TemporaryDirectory() as tmp:
        results = Path(tmp) / "runs"  # a dry run writes nothing; a fresh folder keeps it from finding old runs
        dry_run_once(args, results)  # untimed: resolves and memoises the plan
        times = [dry_run_once(args, results) for _ in range(rounds)]
    rows = []
    for i, clock in enumerate(("wall", "cpu")):
        med, low, high = interleaved.median_interval([t[i] for t in times])
        goal = "-" if clock == "wall" else f"< {GOAL_CPU_S:.1f} s: {'met' if med < GOAL_CPU_S else 'NOT met'}"
        rows.append({"clock": clock, "median_s": med, "low_s": low, "high_s": high, "rounds": rounds, "goal": goal})
    return rows, times[-1][2]


def planned(said: str) -> str:
    """'666 runs' from a dry run's output (its table may wrap the sentence)."""
    m = re.search(r"(\d+) runs", " ".join(said.split()))
    return m.group(0) if m else "?"


COLUMNS = [("clock", "clock"), ("median_s", "median (s)"), ("low_s", "95% low"), ("high_s", "95% high"),
           ("rounds", "rounds"), ("goal", "goal")]
