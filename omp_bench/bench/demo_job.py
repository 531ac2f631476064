"""`make demo`'s job (after install) in this checkout against the same job in another one (a baseline commit with
its own venv), in interleaved rounds: wall time and CPU time with the run's workers, the paired ratio, and each
round's final success with the baseline's Wilson interval. Each round writes a fresh results folder, so nothing
is skipped as done; the expert demos come from the shared cache (both checkouts key them alike), so the job timed
is training and evaluation, as `make demo` runs it once its demos exist."""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from omp_bench.bench import interleaved
from omp_bench.core import rundir
from omp_bench.core.errors import UserError

# What `make demo` runs after install (tests/bench/test_demo_job.py holds the Makefile's recipe to it).
DEMO_TASK, DEMO_METHOD = "metaworld-drawer-close", "omp-dde"
DEMO_JOB = ["run", "--tasks", DEMO_TASK, "--methods", DEMO_METHOD, "--seeds", "0", "--profile", "quick",
            "--set", "train.epochs=25", "--set", "eval.video_episodes=2", "--experiment", "demo"]
THIS = "this checkout"


def baseline_command(baseline: Path) -> list[str]:
    """The baseline checkout's own omp-bench (its venv, its code): a checkout made by `make install` there."""
    exe = Path(baseline) / ".venv" / "bin" / "omp-bench"
    if not exe.is_file():
        raise UserError(f"--baseline {baseline}: no {exe.relative_to(baseline)} there; run `make install` in that "
                        "checkout first (git worktree add DIR COMMIT && make -C DIR install)")
    return [str(exe)]


def final_evaluation(results: Path) -> dict:
    """The last evaluation line of the job's one run."""
    run = results / "demo" / DEMO_METHOD / DEMO_TASK / "seed0"
    lines = rundir.evaluations(run)
    if not lines:
        raise RuntimeError(f"the job wrote no evaluation in {run}")
    return lines[-1]


def compare_demo_job(baseline: Path, rounds: int, label: str) -> tuple[list[interleaved.InterleavedTiming], list]:
    """(timings with the paired ratio to the baseline, per round: (name, final success, episodes))."""
    commands = {label: baseline_command(baseline), THIS: [sys.executable, "-m", "omp_bench.cli"]}
    with tempfile.TemporaryDirectory(prefix="omp-bench-demo-job-") as tmp:
        def job(name: str, folder: str):
            return lambda r: [*commands[name], *DEMO_JOB, "--results", str(Path(tmp) / f"{folder}-{r}")]

        times = interleaved.time_commands({label: job(label, "baseline"), THIS: job(THIS, "this")}, rounds,
                                          warmup=0, timeout=3600)
        finals = []
        for r in range(rounds):
            for name, folder in ((label, "baseline"), (THIS, "this")):
                rec = final_evaluation(Path(tmp) / f"{folder}-{r}")
                finals.append((r, name, rec["success_rate"], rec["episodes"]))
    return interleaved.summarise(times, reference=label), finals


def success_rows(finals: list) -> list[dict]:
    """Per round: each checkout's final success with its Wilson interval, and whether this checkout's lies inside
    the baseline's interval of the same round."""
    from omp_bench.report.scoring import wilson_interval

    rows, baseline_ci = [], {}
    for r, name, success, episodes in finals:
        low, high = wilson_interval(success * episodes, episodes)
        if name != THIS:
            baseline_ci[r] = (low, high)
        inside = "-" if name != THIS else ("yes" if baseline_ci[r][0] <= success <= baseline_ci[r][1] else "NO")
        rows.append({"round": r, "checkout": name, "success": f"{success:.0%}", "episodes": episodes,
                     "wilson": f"[{low:.0%}, {high:.0%}]", "inside_baseline": inside})
    return rows


SUCCESS_COLUMNS = [("round", "round"), ("checkout", "checkout"), ("success", "final success"),
                   ("episodes", "episodes"), ("wilson", "95% Wilson"),
                   ("inside_baseline", "inside the baseline's interval")]
