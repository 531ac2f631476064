"""The study's figures: training curves, speed versus success (the paper's first figure) and the distribution of
the demonstrations' action-velocity magnitudes (its evidence for gradient starvation). PNG and PDF."""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omp_bench.core import rundir
from omp_bench.report import tables
from omp_bench.core.errors import UserError
from omp_bench.report.plots import pyplot, save_figure


@dataclass
class Curve:
    """One method's success (%) against epoch on one task: mean and std over its seeds at each epoch."""
    label: str
    epochs: list[int]
    mean: np.ndarray
    std: np.ndarray
    seeds: int


def success_curves(runs: list[tables.RunScore]) -> dict[str, list[Curve]]:
    """task -> its curves, one per method/variant in name order, from the runs' eval.jsonl (the training-curve
    figure and the results site draw the same numbers)."""
    by_task: dict[str, dict[str, list[dict[int, float]]]] = {}
    for r in runs:
        label = tables.METHOD_DISPLAY.get(r.method, r.method) + (f" {r.variant}" if r.variant else "")
        curve = {int(e["epoch"]): 100 * float(e["success_rate"]) for e in rundir.evaluations(r.path)}
        if curve:
            by_task.setdefault(r.task, {}).setdefault(label, []).append(curve)
    out = {}
    for task, by_label in sorted(by_task.items()):
        out[task] = []
        for label, per_seed in sorted(by_label.items()):
            epochs = sorted(set().union(*per_seed))
            values = np.array([[c.get(e, np.nan) for e in epochs] for c in per_seed])
            with warnings.catch_warnings():  # an epoch that no seed has reached yet is NaN, not a warning
                warnings.simplefilter("ignore", RuntimeWarning)
                out[task].append(Curve(label, epochs, np.nanmean(values, 0), np.nanstd(values, 0), len(per_seed)))
    return out


def footnote(fig, text: str, runs, y: float = -0.02) -> None:
    """How the figure was made, under it (bbox_inches="tight" keeps it in the file): the figure's own sentence, then
    the sentences every results table's caption carries about its runs (tables.provenance_line)."""
    text = text if not text or text.endswith(".") else text + "."
    fig.text(0.0, y, f"{text} {tables.provenance_line(runs)}".strip(), fontsize=7, ha="left", va="top", wrap=True)


def training_curves(results: Path, out: Path, experiment: str | None = None) -> list[Path]:
    """Success against epoch, mean and std band over seeds, one panel per task, one line per method/variant."""
    runs = tables.collect(results, experiment)
    if not runs:
        raise UserError(f"no runs under {results}")
    plt = pyplot()
    task_names = sorted({r.task for r in runs})
    cols = min(4, len(task_names))
    rows_n = int(np.ceil(len(task_names) / cols))
    fig, axes = plt.subplots(rows_n, cols, figsize=(4 * cols, 3 * rows_n), squeeze=False)
    curves = success_curves(runs)
    for ax, task in zip(axes.flat, task_names):
        for c in curves.get(task, []):
            ax.plot(c.epochs, c.mean, label=f"{c.label} ({c.seeds} seeds)")
            ax.fill_between(c.epochs, c.mean - c.std, c.mean + c.std, alpha=0.2)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("epoch")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(task_names):]:
        ax.axis("off")
    fig.tight_layout()
    footnote(fig, "Success (%) of each logged evaluation: mean and std band over seeds", runs)
    return save_figure(fig, Path(out) / "curves")


def speed_success(results: Path, latency_json: Path, out: Path, experiment: str | None = None,
                  score: str = "top5") -> list[Path]:
    """Control frequency (chunks/s from the latency profiler) against average success, the score the table uses,
    with its std over seeds as an error bar. Methods are told apart by a legend, not by labels beside the points:
    one-step methods run at nearly the same frequency and their points overlap."""
    import re

    if not Path(latency_json).exists():
        raise UserError(f"missing file: {latency_json}; run `omp-bench bench latency` first")
    lat = json.loads(Path(latency_json).read_text())
    hz = {r["method"]: r["chunk_hz"] for r in lat["rows"] if r.get("runtime", "torch") == "torch"}
    runs = tables.collect(results, experiment, score)
    rows, _ = tables.build_rows("main", runs, with_paper=False)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    shown = [r for r in rows if r.cells["average"].mean is not None and r.method in hz]
    markers = "osD^vP*X"
    for i, r in enumerate(shown):
        cell = r.cells["average"]
        ax.errorbar(hz[r.method], cell.mean, yerr=cell.std if cell.max_seeds > 1 else None, fmt=markers[i % 8],
                    ms=7, capsize=3, alpha=0.8, label=f"{r.label} (NFE {r.nfe}; {cell.tasks_present} tasks, "
                                                     f"n={cell.max_seeds})")
    ax.set_xscale("log")
    ax.set_xlabel(f"control frequency (action chunks / s), {lat['header'].get('device')}")
    ax.set_ylabel(f"average success (%), {score}")
    ax.legend(fontsize=7, loc="best")
    top = re.fullmatch(r"top-?(\d+)", score.strip().lower())
    short = [r for r in runs if top and r.score is not None and r.evaluations < int(top.group(1))]
    if short:  # the top-k of fewer than k evaluations averages every one of them, the untrained epoch 0 too
        ax.set_title(f"{len(short)} of {len(runs)} runs have fewer than {top.group(1)} evaluations: their {score} "
                     "includes the epoch-0 evaluation", fontsize=7)
    fig.tight_layout()
    footnote(fig, f"Average success: the `{score}` score, task-weighted; control frequency: {latency_json}", runs)
    return save_figure(fig, Path(out) / "speed_success")


def velocity_magnitudes(action: np.ndarray, episode_ends: np.ndarray, family: str) -> np.ndarray:
    """Per-step action-velocity magnitudes, normalised by the task's maximum. Meta-World actions are end-effector
    displacements (a velocity): ||a[:3]||. Adroit actions are joint targets: ||a_{t+1} - a_t|| within episodes."""
    if family == "metaworld":
        v = np.linalg.norm(action[:, :3], axis=1)
    else:
        starts = np.concatenate([[0], episode_ends[:-1]])
        v = np.concatenate([np.linalg.norm(np.diff(action[s:e], axis=0), axis=1)
                            for s, e in zip(starts, episode_ends)])
    return v / max(float(v.max()), 1e-12)


def velocity_distribution(datasets: dict[str, Path], out: Path) -> list[Path]:
    from omp_bench.envs import tasks
    from omp_bench.data.zarr_io import read_dataset

    plt = pyplot()
    fig, axes = plt.subplots(1, len(datasets), figsize=(3.2 * len(datasets), 2.8), squeeze=False)
    for ax, (task, path) in zip(axes[0], datasets.items()):
        arrays, ends = read_dataset(path, keys=("action",))
        v = velocity_magnitudes(arrays["action"], ends, tasks.get(task).family)
        ax.hist(v, bins=40, density=True, color="#1f77b4", alpha=0.8)
        ax.set_title(f"{task}\n{(v < 0.4).mean():.0%} of steps below 0.4", fontsize=8)
        ax.set_xlabel("normalised velocity magnitude")
    axes[0][0].set_ylabel("density")
    fig.tight_layout()
    return save_figure(fig, Path(out) / "velocity")
