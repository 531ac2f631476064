"""Aggregate statistics a reviewer can trust from a handful of seeds, with `rliable` (Agarwal et al., "Deep RL at
the Edge of the Statistical Precipice", NeurIPS 2021).

From the same per-run scores the tables use (`--score top5|max|last|last-k|top5-reeval`), per method:
interquartile mean (IQM), mean, median and optimality gap over the suite and each paper group, each with a 95%
stratified bootstrap interval (runs resampled within each task), and the probability of improvement
P(X > Y) for every ordered pair of methods.

rliable needs a complete runs x tasks matrix. A partial sweep (a task without some seed) is reduced to its largest
complete block: the seed set S and the tasks that have every seed of S, chosen to keep the most runs; every
aggregate names the tasks and seeds it covers and the runs it left out, never silently averaging over fewer.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np

from omp_bench.report import tables
from omp_bench.report.render import latex_escape, table_text
from omp_bench.report.scoring import wilson_interval  # noqa: F401 (kept importable from here)
from omp_bench.report.tables import RunScore

METRICS = ("IQM", "Mean", "Median", "Optimality gap")
SUITE = "All tasks"
DEFAULT_REPS = 2000  # bootstrap resamples; rliable's paper used 50,000 (set --reps for a final figure)
CONFIDENCE = 0.95


@dataclass
class Block:
    """A complete scores matrix (seeds x tasks, success in [0, 1]) and what it left out of the runs it was given."""
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    scores: np.ndarray
    left_out: tuple[str, ...] = ()  # "task seed k" for every run outside the block (scored or not yet)

    @property
    def runs(self) -> int:
        return int(self.scores.size)


def complete_block(runs: list[RunScore]) -> Block | None:
    """The largest seeds x tasks block in which every cell has a scored run (None: no scored run).

    Candidates are each task's own seed set S with every task holding all of S; the block with the most runs
    wins (then more tasks, then the task names) so the choice does not depend on the order runs were read."""
    by_task: dict[str, dict[int, float]] = {}
    for r in runs:
        if r.score is not None:
            by_task.setdefault(r.task, {})[r.seed] = r.score
    if not by_task:
        return None
    best = None
    for seeds in sorted({tuple(sorted(s)) for s in by_task.values()}):  # sorted: a tie keeps the first
        members = tuple(sorted(t for t, s in by_task.items() if set(seeds) <= s.keys()))
        key = (len(seeds) * len(members), len(members))
        if best is None or key > best[0]:
            best = (key, seeds, members)
    _, seeds, members = best
    scores = np.array([[by_task[t][s] for t in members] for s in seeds], dtype=float)
    left = tuple(f"{t} seed {s}" for t in sorted(by_task) for s in sorted(by_task[t])
                 if t not in members or s not in seeds)
    unscored = tuple(f"{r.task} seed {r.seed} ({'no score yet' if r.evaluated else tables.NOT_EVALUATED})"
                     for r in sorted(runs, key=lambda r: (r.task, r.seed)) if r.score is None)
    return Block(members, seeds, scores, left + unscored)


def aggregate_metrics(scores: np.ndarray) -> np.ndarray:
    """rliable's four aggregates of a runs x tasks matrix: IQM, mean, median, optimality gap (threshold 1)."""
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores),
                     metrics.aggregate_median(scores), metrics.aggregate_optimality_gap(scores)])


@contextlib.contextmanager
def seeded(seed: int):
    """rliable's bootstrap draws from numpy's global RNG: seed it for a reproducible interval, then restore it."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


@dataclass
class Aggregate:
    method: str  # display label, e.g. "OMP-DDE" or "OMP-DDE -L_DA"
    group: str
    tasks_expected: int
    block: Block
    point: dict[str, float] = field(default_factory=dict)
    low: dict[str, float] = field(default_factory=dict)
    high: dict[str, float] = field(default_factory=dict)


@dataclass
class Improvement:
    x: str
    y: str
    tasks: tuple[str, ...]
    runs_x: int
    runs_y: int
    point: float
    low: float
    high: float


def groups() -> list[tuple[str, tuple[str, ...]]]:
    """The paper's groups (Adroit, Meta-World Easy / Medium / Hard / Very Hard) as (title, tasks)."""
    cols = tables.paper_columns()
    adroit = tuple(t for c in cols if not c.key.startswith("mw_") for t in c.tasks)
    return [(f"Adroit ({len(adroit)})", adroit)] + [(c.title, c.tasks) for c in cols if c.key.startswith("mw_")]


def method_label(method: str, variant: str) -> str:
    return tables.METHOD_DISPLAY.get(method, method) + (f" {variant}" if variant else "")


def by_method(runs: list[RunScore]) -> dict[str, list[RunScore]]:
    """Runs keyed by method label, in the paper's row order."""
    out: dict[str, list[RunScore]] = {}
    for r in runs:
        out.setdefault(method_label(r.method, r.variant), []).append(r)
    order = tables.PAPER_ROW_ORDER
    return dict(sorted(out.items(), key=lambda kv: (order.index(kv[0].split(" ")[0])
                                                    if kv[0].split(" ")[0] in order else 99, kv[0])))


def method_blocks(runs: list[RunScore]) -> dict[str, Block]:
    """Each method's complete block over all its tasks (methods without a scored run left out)."""
    blocks = {label: complete_block(rs) for label, rs in by_method(runs).items()}
    return {k: b for k, b in blocks.items() if b is not None}


def aggregates(runs: list[RunScore], reps: int = DEFAULT_REPS, seed: int = 0) -> list[Aggregate]:
    """Per method: the suite (every task it has) and each paper group it has runs in, with 95% intervals."""
    from rliable import library

    # the suite expects every task the sweep has a run of; a group, the paper's tasks of that group
    # (a run trained without evaluation has no score to expect: tables.not_evaluated_line names those)
    scopes = [(SUITE, None, len({r.task for r in runs if r.evaluated}))] + [(title, set(ts), len(ts))
                                                                          for title, ts in groups()]
    out = []
    for label, method_runs in by_method(runs).items():
        for title, members, expected in scopes:
            chosen = [r for r in method_runs if members is None or r.task in members]
            block = complete_block(chosen)
            if block is None:
                continue
            with seeded(seed):
                point, interval = library.get_interval_estimates(
                    {label: block.scores}, aggregate_metrics, reps=reps, confidence_interval_size=CONFIDENCE)
            agg = Aggregate(label, title, expected, block)
            for i, m in enumerate(METRICS):
                agg.point[m] = float(point[label][i])
                agg.low[m], agg.high[m] = float(interval[label][0][i]), float(interval[label][1][i])
            out.append(agg)
    return out


def improvements(runs: list[RunScore], reps: int = DEFAULT_REPS, seed: int = 0) -> list[Improvement]:
    """P(X > Y) for every ordered pair of methods, over the tasks both have (each method's own complete block).

    P(Y > X) = 1 - P(X > Y) exactly (ties count one half), so each unordered pair is bootstrapped once and the
    reverse interval is the mirror of the same resamples."""
    from rliable import library, metrics

    blocks = method_blocks(runs)
    labels = list(blocks)
    out = []
    for i, x in enumerate(labels):
        for y in labels[i + 1:]:
            common = tuple(t for t in blocks[x].tasks if t in blocks[y].tasks)
            if not common:
                continue
            sx = blocks[x].scores[:, [blocks[x].tasks.index(t) for t in common]]
            sy = blocks[y].scores[:, [blocks[y].tasks.index(t) for t in common]]
            with seeded(seed):
                point, interval = library.get_interval_estimates(
                    {"xy": [sx, sy]}, metrics.probability_of_improvement, reps=reps,
                    confidence_interval_size=CONFIDENCE)
            p, lo, hi = float(point["xy"]), float(interval["xy"][0][0]), float(interval["xy"][1][0])
            out.append(Improvement(x, y, common, sx.shape[0], sy.shape[0], p, lo, hi))
            out.append(Improvement(y, x, common, sy.shape[0], sx.shape[0], 1 - p, 1 - hi, 1 - lo))
    return out


def performance_profiles(runs: list[RunScore], taus: np.ndarray, reps: int = DEFAULT_REPS, seed: int = 0):
    """Score distributions (fraction of runs with score > tau) per method with 95% bands, over each method's
    complete block: (profiles, intervals, blocks) keyed by method label."""
    from rliable import library

    blocks = method_blocks(runs)
    with seeded(seed):
        profiles, intervals = library.create_performance_profile(
            {k: b.scores for k, b in blocks.items()}, taus, reps=reps, confidence_interval_size=CONFIDENCE)
    return profiles, intervals, blocks


# -- rendering ------------------------------------------------------------------------------------------------
def _pct(v: float) -> str:
    return f"{100 * v:.1f}"


def _interval(point: float, low: float, high: float) -> str:
    return f"{_pct(point)} [{_pct(low)}, {_pct(high)}]"


def render(aggs: list[Aggregate], imps: list[Improvement], fmt: str, score: str, reps: int, seed: int,
           provenance: str = "") -> str:
    """The --stats section: aggregates, then pairwise P(X > Y), then what each aggregate covers. `provenance`: how
    the runs' numbers were obtained (tables.provenance_line, as every table says it): in the caption, and in CSV
    a column of every row."""
    if fmt == "csv":
        return _csv(aggs, imps, provenance)
    return "\n".join(table_text(head, rows, fmt, caption=caption)
                     for head, rows, caption in stats_tables(aggs, imps, score, reps, seed, provenance))


def stats_tables(aggs: list[Aggregate], imps: list[Improvement], score: str, reps: int, seed: int,
                 provenance: str = "") -> list[tuple[list[str], list[list[str]], str]]:
    """The --stats section's two tables, aggregates then pairwise P(X > Y), as (headers, rows, caption): what
    render writes as Markdown or LaTeX and the results site as HTML."""
    agg_head = ["Method", "Group", "Runs", "Tasks", "Seeds"] + list(METRICS)
    agg_rows = [[a.method, a.group, str(a.block.runs), f"{len(a.block.tasks)}/{a.tasks_expected}",
                 ",".join(map(str, a.block.seeds))]
                + [_interval(a.point[m], a.low[m], a.high[m]) for m in METRICS] for a in aggs]
    imp_head = ["X", "Y", "P(X > Y)", "Tasks", "Runs X", "Runs Y"]
    imp_rows = [[i.x, i.y, f"{i.point:.2f} [{i.low:.2f}, {i.high:.2f}]", str(len(i.tasks)), str(i.runs_x),
                 str(i.runs_y)] for i in imps]
    how = (f"Per-run score: {score}. Point estimate [95% stratified bootstrap interval, {reps} resamples, "
           f"seed {seed}] with rliable; success in percent; optimality gap: 100 minus the mean of scores clipped "
           "at 100 (lower is better). Runs: runs x tasks behind each aggregate; Tasks: covered/expected.")
    left = sorted({f"{a.method}: {', '.join(a.block.left_out)}" for a in aggs if a.block.left_out})
    notes = [how] + ([provenance] if provenance else []) + ([f"Left out (not in the largest complete tasks x seeds block): {'; '.join(left)}."]
                     if left else [])
    imp_note = ("P(X > Y): probability that a run of X scores above a run of Y on the same task (ties count "
                "one half), averaged over the tasks both methods cover; [95% interval].")
    return [(agg_head, agg_rows, " ".join(notes)), (imp_head, imp_rows, imp_note)]


def _csv(aggs: list[Aggregate], imps: list[Improvement], provenance: str = "") -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["kind", "method", "group", "other", "metric", "value", "low", "high", "runs", "tasks", "seeds",
                "left_out", "provenance"])
    for a in aggs:
        for m in METRICS:
            w.writerow(["aggregate", a.method, a.group, "", m, f"{a.point[m]:.4f}", f"{a.low[m]:.4f}",
                        f"{a.high[m]:.4f}", a.block.runs, " ".join(a.block.tasks),
                        " ".join(map(str, a.block.seeds)), "; ".join(a.block.left_out), provenance])
    for i in imps:
        w.writerow(["improvement", i.x, SUITE, i.y, "P(X > Y)", f"{i.point:.4f}", f"{i.low:.4f}", f"{i.high:.4f}",
                    f"{i.runs_x}/{i.runs_y}", " ".join(i.tasks), "", "", provenance])
    return buf.getvalue()


def report(runs: list[RunScore], fmt: str = "markdown", score: str = "top5", reps: int = DEFAULT_REPS,
           seed: int = 0) -> str:
    """The `table --stats` section for a list of scored runs."""
    from omp_bench.core.errors import UserError

    from omp_bench.core import rundir

    if not any(r.score is not None for r in runs):
        why = "; every one was trained without evaluation (eval.enabled false)" if runs and not any(
            r.evaluated for r in runs) else " yet"
        raise UserError(f"no run has a {score!r} score{why}; nothing to aggregate")
    text = render(aggregates(runs, reps, seed), improvements(runs, reps, seed), fmt, score, reps, seed,
                  " ".join(p for p in (tables.provenance_line(runs), tables.not_evaluated_line(runs)) if p))
    unfinished = [f"{method_label(r.method, r.variant)} {r.task} seed {r.seed}" for r in runs
                  if r.score is not None and rundir.read_status(r.path).get("state") != "done"]
    if unfinished and fmt != "csv":  # their score so far is in the aggregates: say so
        note = f"Still training (scored on the evaluations so far): {'; '.join(unfinished)}."
        text += "\n" + (f"\\noindent {latex_escape(note)}\n" if fmt == "latex" else note + "\n")
    return text
