"""What the results site costs on a sweep-sized experiment: `omp-bench report` of a synthetic folder of N runs
(default 100: 5 methods x 10 tasks x 2 seeds), in a fresh interpreter as a user types it, four ways: cold (an
empty --out: every page, asset, video and statistics figure written), warm (nothing changed: the statistics are
read back from site/.cache/stats.json), after one new evaluation with --stats-every 3600 (the pages rebuilt, the
statistics kept: what a --watch rebuild costs) and after one new evaluation (a score changed: the statistics and
their figures are recomputed), each timed over rounds. Wall and CPU time of the child process (its CPU from the
kernel's accounting of children, so other processes' load does not count).

The run folders are real in form, not in content: config.yaml resolved from the smoke profile, status.json,
environment.json of this machine, eval.jsonl with 13 evaluations of 20 episodes, train.jsonl of 300 steps, top-5
checkpoint files (empty) and two rollout videos each (a few frames written by the video writer). The goal, a
speed target so here and not in a unit test: a re-run of a 100-run experiment in seconds."""
from __future__ import annotations

import random
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from omp_bench.bench import interleaved
from omp_bench.bench.interleaved import child_cpu
from omp_bench.core import rundir, store
from omp_bench.core.errors import UserError
from omp_bench.core.imports import own_module_command

METHODS = ("omp-dde", "omp-jvp", "mp1", "flowpolicy", "dp3")
EVALUATIONS, EPISODES, TRAIN_LINES, VIDEOS = 13, 20, 300, 2
GOAL_WARM_S = 10.0  # "seconds": a re-run while the sweep goes on
KEPT = "one new evaluation, --stats-every 3600"  # what a --watch rebuild costs between statistics


def synthetic_experiment(experiment_dir: Path, runs: int, seed: int = 0) -> int:
    """Write `runs` finished run folders (methods x tasks x 2 seeds, tasks from the registry) into experiment_dir."""
    from omp_bench.core import config, stack
    from omp_bench.envs import tasks
    from omp_bench.run import video

    import numpy as np

    rng = random.Random(seed)
    task_names = [t for t, s in tasks.registry().items() if s.family == "metaworld"]
    per_task = 2 * len(METHODS)
    if runs < 1 or runs > per_task * len(task_names):
        raise UserError(f"--runs must be between 1 and {per_task * len(task_names)}, got {runs}")
    environment = stack.stack("cpu")
    frames = [np.full((video.FRAME_SIZE, video.FRAME_SIZE, 3), (20 * i, 120, 200), np.uint8) for i in range(8)]
    clip = video.write_mp4(frames, experiment_dir / ".clip.mp4")
    made = 0
    for task in task_names:
        for method in METHODS:
            for run_seed in (0, 1):
                if made == runs:
                    break
                cfg = config.resolve(method, task, run_seed, "smoke")
                run_dir = rundir.RunKey(method, "", task, run_seed).path(experiment_dir)
                rundir.claim(run_dir, cfg.config_hash(), cfg.to_dict())
                rundir.write_status(run_dir, state="done", epoch=EVALUATIONS - 1, epochs=EVALUATIONS - 1, nfe=1)
                store.atomic_write_json(rundir.environment_file(run_dir), environment)
                evals, level = [], rng.random()
                for epoch in range(EVALUATIONS):
                    per_episode = [float(rng.random() < level * epoch / EVALUATIONS) for _ in range(EPISODES)]
                    seeds = [rng.randrange(2 ** 31) for _ in range(EPISODES)]
                    evals.append({"epoch": epoch, "step": 100 * epoch, "episodes": EPISODES, "seeds": seeds,
                                  "per_episode": per_episode, "successes": sum(per_episode),
                                  "success_rate": sum(per_episode) / EPISODES, "seed_protocol": "fixed"})
                    for s in seeds[:VIDEOS] if epoch == EVALUATIONS - 1 else ():
                        shutil.copy(clip, _mkdir(rundir.eval_video_file(run_dir, epoch, s)))
                store.rewrite_jsonl(rundir.eval_log(run_dir), evals)
                store.rewrite_jsonl(rundir.train_log(run_dir), [
                    {"epoch": i // 25, "step": 5 * i, "loss": 2.0 / (1 + i / 50) + 0.1 * rng.random()}
                    for i in range(TRAIN_LINES)])
                for _, epoch in sorted((e["success_rate"], e["epoch"]) for e in evals)[-5:]:
                    _mkdir(rundir.top_checkpoint_file(run_dir, epoch)).touch()
                made += 1
    clip.unlink()
    return made


def _mkdir(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def report_once(results: Path, out: Path, reps: int, *extra: str) -> tuple[float, float]:
    """(wall s, CPU s) of one `omp-bench report` in a fresh interpreter."""
    c0, t0 = child_cpu(), time.perf_counter()
    res = subprocess.run([*own_module_command("omp_bench.cli"), "report", "--experiment", "bench", "--results",
                          str(results), "--out", str(out), "--reps", str(reps), *extra], capture_output=True,
                         text=True, timeout=3600)
    if res.returncode != 0:
        raise UserError(f"omp-bench report failed: {(res.stderr.strip().splitlines() or ['?'])[-1]}")
    return time.perf_counter() - t0, child_cpu() - c0


def _add_evaluation(results: Path) -> None:
    """One more evaluation of the first run: its score changes, so the statistics must be recomputed."""
    _, run_dir = next(rundir.find_runs(results / "bench"))
    evals = rundir.evaluations(run_dir)
    store.append_jsonl(rundir.eval_log(run_dir), {**evals[-1], "epoch": evals[-1]["epoch"] + 1,
                                                  "success_rate": 1.0 - evals[-1]["success_rate"]})


def time_report(runs: int, rounds: int, reps: int) -> tuple[list[dict], int]:
    """Rows (case, clock, median, 95% interval, goal) and the number of runs the folder holds."""
    with tempfile.TemporaryDirectory() as tmp:
        results = Path(tmp) / "runs"
        made = synthetic_experiment(results / "bench", runs)
        cases: dict[str, list[tuple[float, float]]] = {"cold": [], "warm": [], KEPT: [], "one new evaluation": []}
        for i in range(rounds):
            out = Path(tmp) / f"site{i}"
            cases["cold"].append(report_once(results, out, reps))
            cases["warm"].append(report_once(results, out, reps))
            _add_evaluation(results)
            cases[KEPT].append(report_once(results, out, reps, "--stats-every", "3600"))
            cases["one new evaluation"].append(report_once(results, out, reps))
    rows = []
    for case, times in cases.items():
        for k, clock in enumerate(("wall", "cpu")):
            med, low, high = interleaved.median_interval([t[k] for t in times])
            goal = (f"< {GOAL_WARM_S:.0f} s: {'met' if med < GOAL_WARM_S else 'NOT met'}"
                    if case in ("warm", KEPT) and clock == "cpu" else "-")
            rows.append({"case": case, "clock": clock, "median_s": med, "low_s": low, "high_s": high,
                         "rounds": rounds, "goal": goal})
    return rows, made


COLUMNS = [("case", "case"), ("clock", "clock"), ("median_s", "median (s)"), ("low_s", "95% low"),
           ("high_s", "95% high"), ("rounds", "rounds"), ("goal", "goal")]
