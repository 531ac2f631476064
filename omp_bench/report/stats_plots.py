"""The statistics' figures, drawn with rliable's own plotting helpers: aggregate metrics with 95% intervals
(`omp-bench plot intervals`), performance profiles with bands (`plot profiles`) and the probability of
improvement (`plot improvement`). PNG and PDF, written atomically like every other figure."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from omp_bench.core.errors import UserError
from omp_bench.report import stats, tables
from omp_bench.report.figures import footnote as _footnote
from omp_bench.report.plots import pyplot, save_figure


def _scored_runs(results: Path, experiment: str | None, score: str):
    runs = tables.collect(results, experiment, score)
    if not any(r.score is not None for r in runs):
        raise UserError(f"no run under {results}{'/' + experiment if experiment else ''} has a {score!r} score yet")
    return runs


def method_colors(labels) -> dict[str, str]:
    import seaborn as sns

    return dict(zip(labels, sns.color_palette("colorblind", len(labels)).as_hex()))


def _coverage(blocks: dict[str, stats.Block]) -> str:
    return "; ".join(f"{k}: {b.runs} runs ({len(b.tasks)} tasks x seeds {','.join(map(str, b.seeds))})"
                     for k, b in blocks.items())


def intervals(results: Path, out: Path, experiment: str | None = None, score: str = "top5",
              reps: int = stats.DEFAULT_REPS, seed: int = 0, runs=None, aggs=None) -> list[Path]:
    """IQM, mean, median and optimality gap over all tasks, one row per method, with 95% bootstrap intervals.
    `runs`, `aggs`: the runs and their stats.aggregates when the caller has them already (the results site)."""
    pyplot()
    from rliable import plot_utils

    runs = runs if runs is not None else _scored_runs(results, experiment, score)
    aggs = [a for a in (aggs if aggs is not None else stats.aggregates(runs, reps, seed)) if a.group == stats.SUITE]
    point = {a.method: np.array([100 * a.point[m] for m in stats.METRICS]) for a in aggs}
    interval = {a.method: np.array([[100 * a.low[m] for m in stats.METRICS],
                                    [100 * a.high[m] for m in stats.METRICS]]) for a in aggs}
    labels = [a.method for a in aggs]
    fig, axes = plot_utils.plot_interval_estimates(point, interval, metric_names=list(stats.METRICS),
                                                   algorithms=labels[::-1], colors=method_colors(labels), xlabel="",
                                                   subfigure_width=2.6, row_height=0.5)
    for ax in np.atleast_1d(axes):  # rliable draws for a slide (xx-large); a README figure wants smaller text
        ax.tick_params(labelsize=8)
        ax.title.set_fontsize(10)
    np.atleast_1d(axes)[0].set_yticklabels(labels[::-1], fontsize=9)
    height = fig.get_size_inches()[1]
    fig.text(0.45, -0.35 / height, f"success (%), per-run score {score}; black tick: point estimate, bar: 95% "
             "interval", ha="center", va="top", fontsize=9)
    _footnote(fig, f"Stratified bootstrap over runs within each task ({reps} resamples, seed {seed}); optimality "
                   "gap: lower is better. " + _coverage({a.method: a.block for a in aggs}), runs, y=-0.6 / height)
    return save_figure(fig, Path(out) / "intervals")


def profiles(results: Path, out: Path, experiment: str | None = None, score: str = "top5",
             reps: int = stats.DEFAULT_REPS, seed: int = 0, runs=None) -> list[Path]:
    """Fraction of runs whose score exceeds tau, for tau from 0 to 100%, with 95% bands (score distributions)."""
    plt = pyplot()
    from rliable import plot_utils

    taus = np.linspace(0.0, 1.0, 101)
    runs = runs if runs is not None else _scored_runs(results, experiment, score)
    prof, bands, blocks = stats.performance_profiles(runs, taus, reps, seed)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    plot_utils.plot_performance_profiles(prof, taus * 100, performance_profile_cis=bands, ax=ax,
                                         colors=method_colors(list(prof)), xlabel=r"success threshold $\tau$ (%)",
                                         ylabel=r"fraction of runs with score $> \tau$", labelsize="small",
                                         ticklabelsize="small")
    ax.legend(handles=ax.get_lines(), fontsize=8, loc="upper right", frameon=False)  # the lines, not the bands
    ax.set_title(f"Performance profiles, per-run score {score}", fontsize=9)
    _footnote(fig, f"95% stratified bootstrap bands ({reps} resamples, seed {seed}). " + _coverage(blocks), runs)
    return save_figure(fig, Path(out) / "profiles")


def improvement(results: Path, out: Path, experiment: str | None = None, score: str = "top5",
                reps: int = stats.DEFAULT_REPS, seed: int = 0, runs=None, imps=None) -> list[Path]:
    """P(X > Y) with its 95% interval for each pair, X the later method in the paper's row order. `runs`, `imps`:
    the runs and their stats.improvements when the caller has them already (the results site)."""
    plt = pyplot()
    from rliable import plot_utils

    runs = runs if runs is not None else _scored_runs(results, experiment, score)
    order = list(stats.by_method(runs))
    imps = [i for i in (imps if imps is not None else stats.improvements(runs, reps, seed))
            if order.index(i.x) > order.index(i.y)]
    if not imps:
        raise UserError("the probability of improvement needs two methods with runs on a common task")
    imps.sort(key=lambda i: (-order.index(i.x), order.index(i.y)))
    point = {f"{i.x},{i.y}": np.array([i.point]) for i in imps}
    interval = {f"{i.x},{i.y}": np.array([[i.low], [i.high]]) for i in imps}
    fig, ax = plt.subplots(figsize=(4.6, 0.8 + 0.5 * len(imps)))
    plot_utils.plot_probability_of_improvement(point, interval, ax=ax, colors=list(method_colors(list(point)).values()),
                                               xticks=[0.0, 0.25, 0.5, 0.75, 1.0], labelsize="small",
                                               ticklabelsize="small")
    ax.set_title(f"Probability of improvement, per-run score {score}", fontsize=9)
    _footnote(fig, f"95% stratified bootstrap intervals ({reps} resamples, seed {seed}); 0.5: no difference. "
                   + "; ".join(f"{i.x} vs {i.y}: {len(i.tasks)} tasks, {i.runs_x} and {i.runs_y} runs a task"
                               for i in imps), runs, y=-0.45 / fig.get_size_inches()[1])
    return save_figure(fig, Path(out) / "improvement")


KINDS = {"intervals": intervals, "profiles": profiles, "improvement": improvement}
