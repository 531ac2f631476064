"""`make demo`'s job (after install) in this checkout against the same job in another one (a baseline commit with
its own venv), in interleaved rounds: wall time and CPU time with the run's workers, the paired ratio, and each
round's final success with the baseline's Wilson interval. Each round writes a fresh results folder, so nothing
is skipped as done; the expert demos come from the shared cache (both checkouts key them alike), so the job timed
is training and evaluation, as `make demo` runs it once its demos exist."""
from __future__ import annotations

import functools
import tempfile
from pathlib import Path
from typing import Callable

from omp_bench.bench import interleaved
from omp_bench.core import rundir
from omp_bench.core.errors import UserError
from omp_bench.core.imports import own_module_command

# What `make demo` runs after install (tests/bench/test_demo_job.py holds the Makefile's recipe to it).
DEMO_RUN = rundir.RunKey("omp-dde", "", "metaworld-drawer-close", 0)  # the job's one run
DEMO_EXPERIMENT = "demo"
DEMO_JOB = ["run", "--tasks", DEMO_RUN.task, "--methods", DEMO_RUN.method, "--seeds", str(DEMO_RUN.seed),
            "--profile", "quick", "--set", "train.epochs=25", "--set", "eval.video_episodes=2",
            "--experiment", DEMO_EXPERIMENT]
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
    run = DEMO_RUN.path(Path(results) / DEMO_EXPERIMENT)  # the run folder layout's own rule (core/rundir.py)
    lines = rundir.evaluations(run)
    if not lines:
        raise RuntimeError(f"the job wrote no evaluation in {run}")
    return lines[-1]


def round_commands(commands: dict[str, list[str]], results: Callable[[str, int], Path]) -> dict:
    """{checkout: round -> argv}: each checkout's own omp-bench (`commands`) running make demo's job into its own
    folder of the round (`results(checkout, round)`). Bound per checkout by functools.partial: a lambda in the
    comprehension would see the loop's last argv, and time one checkout twice under both names."""
    return {name: functools.partial(_job, argv, results, name) for name, argv in commands.items()}


def _job(argv: list[str], results: Callable[[str, int], Path], name: str, r: int) -> list[str]:
    return [*argv, *DEMO_JOB, "--results", str(results(name, r))]


def compare_demo_job(baseline: Path, rounds: int, label: str) -> tuple[list[interleaved.InterleavedTiming], list]:
    """(timings with the paired ratio to the baseline, one dict per round: each checkout's wall seconds and final
    evaluation)."""
    commands = {label: baseline_command(baseline), THIS: own_module_command("omp_bench.cli")}
    with tempfile.TemporaryDirectory(prefix="omp-bench-demo-job-") as tmp:
        def results(name: str, r: int) -> Path:  # each checkout's own fresh folder each round
            return Path(tmp) / f"{'this' if name == THIS else 'baseline'}-{r}"

        # Both start in the empty temporary folder: a checkout's run workers are `python -m` children, which import
        # omp_bench from their working directory first (de4d612's do, having no -P), so started in the other
        # checkout they would train with its code; from here each imports its own installation.
        times = interleaved.time_commands(round_commands(commands, results), rounds, warmup=0, timeout=3600,
                                          cwd=tmp)
        per_round = [{"baseline_s": float(times["wall"][label][r]), "this_s": float(times["wall"][THIS][r]),
                      "baseline": final_evaluation(results(label, r)), "this": final_evaluation(results(THIS, r))}
                     for r in range(rounds)]
    return interleaved.summarise(times, reference=label), per_round


def round_rows(per_round: list[dict]) -> list[dict]:
    """Per round: both wall times and their ratio, each checkout's final success, the baseline's Wilson interval,
    and whether this checkout's success lies inside it."""
    from omp_bench.report.scoring import wilson_interval

    rows = []
    for r, x in enumerate(per_round):
        base, this = x["baseline"], x["this"]
        low, high = wilson_interval(base["success_rate"] * base["episodes"], base["episodes"])
        rows.append({"round": r, "baseline_s": f"{x['baseline_s']:.1f}", "this_s": f"{x['this_s']:.1f}",
                     "ratio": f"{x['this_s'] / x['baseline_s']:.3f}",
                     "baseline_success": f"{base['success_rate']:.0%} [{low:.0%}, {high:.0%}]",
                     "this_success": f"{this['success_rate']:.0%} of {this['episodes']}",
                     "inside": "yes" if low <= this["success_rate"] <= high else "NO"})
    return rows


ROUND_COLUMNS = [("round", "round"), ("baseline_s", "baseline wall (s)"), ("this_s", "this checkout wall (s)"),
                 ("ratio", "this / baseline"), ("baseline_success", "baseline final success [95% Wilson]"),
                 ("this_success", "this checkout's"), ("inside", "inside the baseline's interval")]
