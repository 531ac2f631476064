"""Evaluation logs -> the paper's tables (Markdown, LaTeX with booktabs, CSV), beside the paper's own numbers.

Aggregation, in this order: each run's score from its eval.jsonl (`scoring`, top-5 by default); per task the mean
and std over seeds; per column (an Adroit task, a Meta-World difficulty group) the mean of the task means and the
mean of the task stds (the references' convention); "Average" the task-weighted mean over all tasks present. A
column whose tasks are not all present is marked with the count it covers, never silently averaged over fewer.
A plugin task (gym:...) with runs, and a dataset without a simulator (docs/data.md), gets a column of its own
after the paper's, outside the Average, which stays the paper's suite.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from omp_bench.methods import registry as methods
from omp_bench.report import scoring
from omp_bench.core import preflight
from omp_bench.core import rundir
from omp_bench.envs import tasks
from omp_bench.core import resources
from omp_bench.core.errors import UserError
from omp_bench.report.render import latex_escape, table_text

# Display names and row order come from the method registry; the paper's tables also list methods the benchmark
# does not run, and those rows come first, as in the paper.
METHOD_DISPLAY = methods.display_names()
PAPER_ONLY_METHODS = ["DP", "AdaFlow", "CP"]
PAPER_ROW_ORDER = PAPER_ONLY_METHODS + methods.table_order()
LOSS_VARIANTS = ["full", "-L_DA", "-L_dis", "-L_dis-L_DA"]


@dataclass(frozen=True)
class Column:
    key: str  # the paper CSV's prefix, e.g. mw_easy
    title: str
    tasks: tuple[str, ...]
    in_average: bool = True  # false: a plugin task's or a dataset's column, beside the paper's suite, not averaged


def paper_columns() -> list[Column]:
    reg = tasks.registry()
    groups = {g: tuple(n for n, s in reg.items() if s.family == "metaworld" and s.group == g and s.in_paper)
              for g in ("easy", "medium", "hard", "very-hard")}
    return [Column("hammer", "Hammer", ("adroit-hammer",)), Column("door", "Door", ("adroit-door",)),
            Column("pen", "Pen", ("adroit-pen",)),
            Column("mw_easy", f"Easy ({len(groups['easy'])})", groups["easy"]),
            Column("mw_medium", f"Medium ({len(groups['medium'])})", groups["medium"]),
            Column("mw_hard", f"Hard ({len(groups['hard'])})", groups["hard"]),
            Column("mw_very_hard", f"Very Hard ({len(groups['very-hard'])})", groups["very-hard"])]


def columns_for(runs: list["RunScore"]) -> list[Column]:
    """The paper's columns, then one per plugin task and one per dataset without a simulator the runs have (a
    task outside the registry either way)."""
    plugins = sorted({r.task for r in runs if r.task not in tasks.registry()})
    return paper_columns() + [Column(t, t, (t,), in_average=False) for t in plugins]


# -- reading runs ---------------------------------------------------------------------------------------------
@dataclass
class RunScore:
    method: str
    variant: str  # "" for the default settings
    task: str
    seed: int
    score: float | None  # None: no evaluation yet
    evaluations: int
    path: Path
    successes: float = 0.0  # the episodes behind the score (pooled over the evaluations it averages)
    episodes: int = 0
    seed_protocol: str = "fixed"  # fresh | fixed | mixed: how its evaluations drew their episode seeds
    episodes_per_evaluation: tuple[int, ...] = ()  # the episode counts its logged evaluations ran
    evaluated: bool = True  # false: trained with eval.enabled false, never scored (shown "not evaluated", never 0)


def seed_protocol_of(evals: list[dict]) -> str:
    """'fresh' or 'fixed' when every evaluation drew its seeds that way, else 'mixed' (older logs: fixed)."""
    kinds = {e.get("seed_protocol", "fixed") for e in evals}
    return kinds.pop() if len(kinds) == 1 else ("mixed" if kinds else "fixed")


def collect(results: Path, experiment: str | None = None, score: str = "top5") -> list[RunScore]:
    """Every run folder under results[/experiment] with its score."""
    results = preflight.existing_folder(results, "results folder")
    experiments = [results / experiment] if experiment else [p for p in sorted(results.iterdir()) if p.is_dir()]
    if experiment and not experiments[0].exists():
        raise UserError(f"unknown experiment {experiment!r} in {results}; found: "
                        f"{', '.join(sorted(p.name for p in results.iterdir() if p.is_dir()))}")
    runs = []
    for exp in experiments:
        for key, run_dir in rundir.find_runs(exp):
            evals = rundir.evaluations(run_dir)
            value, successes, episodes = scoring.score_with_episodes(run_dir, evals, score)
            runs.append(RunScore(key.method, key.variant, key.task, key.seed, value, len(evals), run_dir, successes,
                                 episodes, seed_protocol_of(evals),
                                 tuple(sorted({int(e["episodes"]) for e in evals if e.get("episodes")})),
                                 bool(evals) or evaluates(run_dir)))
    return runs


NOT_EVALUATED = "not evaluated"


def evaluates(run_dir: Path) -> bool:
    """Whether a run evaluates (eval.enabled in its config.yaml; read only for a run with no evaluation yet)."""
    try:
        return bool(rundir.read_config_dict(run_dir).get("eval", {}).get("enabled", True))
    except UserError:  # an unreadable config: a run like any other, with no score yet
        return True


def not_evaluated_line(runs: list[RunScore], hint: bool = True) -> str:
    """The caption's sentence on runs trained without evaluation: named, and left out of every mean. `hint`: say
    which table lists them (not in that table itself)."""
    unscored = sorted({r.task for r in runs if not r.evaluated})
    if not unscored:
        return ""
    n = sum(not r.evaluated for r in runs)
    return (f"{n} run{'s' if n > 1 else ''} {'were' if n > 1 else 'was'} {NOT_EVALUATED} (eval.enabled false: "
            f"{', '.join(unscored)}) and count in no mean" + ("; `omp-bench table --per-task` lists them."
                                                                if hint else "."))


# -- aggregation ----------------------------------------------------------------------------------------------
@dataclass
class Cell:
    mean: float | None = None
    std: float | None = None
    tasks_present: int = 0
    tasks_expected: int = 0
    seeds: tuple[int, ...] = ()
    missing_seeds: bool = False
    max_seeds: int = 0  # the most seeds any of its tasks has: 1 means a std over seeds does not exist
    paper_mean: float | None = None
    paper_std: float | None = None
    bold: bool = False
    protocols: tuple[str, ...] = ()  # the seed protocols of the runs it averages
    protocol_note: str = ""  # shown in the cell when a table mixes protocols
    not_evaluated: bool = False  # it has runs, none of them evaluated (eval.enabled false): no mean, not 0

    @property
    def complete(self) -> bool:
        return self.tasks_present == self.tasks_expected and not self.missing_seeds


@dataclass
class Row:
    label: str
    method: str
    variant: str
    nfe: str
    cells: dict[str, Cell] = field(default_factory=dict)
    paper_average_printed: float | None = None
    paper_average_recomputed: float | None = None


def task_stats(runs: list[RunScore]) -> dict[str, tuple[float, float, tuple[int, ...]]]:
    """task -> (mean, std over seeds, seeds), scores in percent. Runs without evaluations are left out."""
    by_task: dict[str, dict[int, float]] = {}
    for r in runs:
        if r.score is not None:
            by_task.setdefault(r.task, {})[r.seed] = 100.0 * r.score
    return {t: (float(np.mean(list(s.values()))), float(np.std(list(s.values()))), tuple(sorted(s)))
            for t, s in by_task.items()}


def aggregate(runs: list[RunScore], columns: list[Column], seeds: tuple[int, ...] | None = None) -> dict[str, Cell]:
    stats = task_stats(runs)
    expected_seeds = tuple(sorted(seeds)) if seeds else tuple(sorted({s for _, _, ss in stats.values() for s in ss}))
    cells = {}
    all_present = []
    for col in columns:
        present = [t for t in col.tasks if t in stats]
        cell = Cell(tasks_present=len(present), tasks_expected=len(col.tasks), seeds=expected_seeds,
                    protocols=tuple(sorted({r.seed_protocol for r in runs if r.task in present})))
        if present:
            cell.mean = float(np.mean([stats[t][0] for t in present]))
            cell.std = float(np.mean([stats[t][1] for t in present]))
            cell.missing_seeds = any(stats[t][2] != expected_seeds for t in present)
            cell.max_seeds = max(len(stats[t][2]) for t in present)
        else:
            cell.not_evaluated = _only_unevaluated([r for r in runs if r.task in col.tasks])
        cells[col.key] = cell
        all_present += present if col.in_average else []
    averaged = [c for c in columns if c.in_average]
    avg = Cell(tasks_present=len(all_present), tasks_expected=sum(len(c.tasks) for c in averaged),
               seeds=expected_seeds, protocols=tuple(sorted({r.seed_protocol for r in runs
                                                             if r.task in all_present})))
    if all_present:
        avg.mean = float(np.mean([stats[t][0] for t in all_present]))  # task-weighted
        avg.std = float(np.mean([stats[t][1] for t in all_present]))
        avg.missing_seeds = any(cells[c.key].missing_seeds for c in averaged)
        avg.max_seeds = max(len(stats[t][2]) for t in all_present)
    else:
        avg.not_evaluated = _only_unevaluated([r for r in runs if any(r.task in c.tasks for c in averaged)])
    cells["average"] = avg
    return cells


def _only_unevaluated(runs: list[RunScore]) -> bool:
    return bool(runs) and not any(r.evaluated for r in runs)


# -- the paper's numbers --------------------------------------------------------------------------------------
def read_paper_csv(name: str) -> list[dict]:
    with open(resources.paper_table(name)) as f:
        return list(csv.DictReader(f))


def _num(v: str | None) -> float | None:
    return None if v in (None, "") else float(v)


def recomputed_average(row: dict, columns: list[Column]) -> float:
    """The paper's Average recomputed from its group columns, task-weighted."""
    total = sum(len(c.tasks) for c in columns)
    return sum(len(c.tasks) * float(row[f"{c.key}_mean"]) for c in columns) / total


# -- tables ---------------------------------------------------------------------------------------------------
TABLES = {
    # kind: (paper csv, the csv column naming the variant, variants shown per method)
    "main": ("main_results.csv", "variant", None),
    "ablation": ("main_results.csv", "variant", LOSS_VARIANTS),
    "epsilon": ("epsilon_sensitivity.csv", "epsilon", None),
    "horizon": ("horizon_sensitivity.csv", "horizon_setting", None),
}


def normalise_variant(kind: str, variant: str) -> str:
    """A run folder's variant name -> the paper's label for it."""
    v = variant.strip()
    if kind in ("main", "ablation"):
        aliases = {"": "full", "full": "full", "no-da": "-L_DA", "-l_da": "-L_DA", "no-disp": "-L_dis",
                   "-l_dis": "-L_dis", "no-da-no-disp": "-L_dis-L_DA", "-l_dis-l_da": "-L_dis-L_DA",
                   "no-disp-no-da": "-L_dis-L_DA", "-l_da-l_dis": "-L_dis-L_DA"}
        return aliases.get(v.lower(), v)
    if kind == "epsilon":
        for prefix in ("epsilon-", "epsilon=", "eps-", "eps="):
            if v.startswith(prefix):
                v = v[len(prefix):]
        try:
            return repr(float(v)) if v else "0.005"
        except ValueError:
            return v
    return v or "short"


def build_rows(kind: str, runs: list[RunScore], with_paper: bool, seeds=None) -> tuple[list[Row], list[Column]]:
    if kind not in TABLES:
        raise UserError(f"unknown table {kind!r}; allowed: {', '.join(TABLES)}")
    csv_name, variant_col, shown_variants = TABLES[kind]
    columns = columns_for(runs)
    published = [c for c in columns if c.in_average]
    paper = read_paper_csv(csv_name)
    if kind in ("main", "ablation"):
        paper = [r for r in paper if (r["table"] == "main") == (kind == "main") or (kind == "ablation"
                                                                                     and r["variant"] == "full")]
    measured: dict[tuple[str, str], list[RunScore]] = {}
    for r in runs:
        key = (METHOD_DISPLAY.get(r.method, r.method), normalise_variant(kind, r.variant))
        measured.setdefault(key, []).append(r)

    def paper_key(row: dict) -> tuple[str, str]:
        v = row[variant_col] if variant_col in row else ""
        if kind == "epsilon":
            v = repr(float(v))
        if kind == "main":
            v = "full"
        return row["method"], v or "full"

    keys: list[tuple[str, str]] = []
    if with_paper:
        paper_sorted = sorted(paper, key=lambda r: PAPER_ROW_ORDER.index(r["method"])
                              if r["method"] in PAPER_ROW_ORDER else 99)
        keys = [paper_key(r) for r in paper_sorted]
    for k in sorted(measured, key=lambda k: (PAPER_ROW_ORDER.index(k[0]) if k[0] in PAPER_ROW_ORDER else 99, k[1])):
        if kind == "main" and k[1] != "full":
            continue
        if shown_variants and k[1] not in shown_variants:
            continue
        if k not in keys:
            keys.append(k)
    paper_by_key = {paper_key(r): r for r in paper}
    reverse = {v: k for k, v in METHOD_DISPLAY.items()}
    rows = []
    for method_label, variant in keys:
        runs_k = measured.get((method_label, variant), [])
        method = reverse.get(method_label, method_label)
        nfe = ""
        p = paper_by_key.get((method_label, variant))
        if runs_k:
            nfe = str(_nfe_of_runs(runs_k))
        elif p is not None:
            nfe = p.get("nfe") or "-"
        elif method in methods.REGISTRY:
            nfe = str(methods.get(method).nfe)
        label = method_label if kind == "main" or variant in ("full", "") else f"{method_label} {variant}"
        if kind == "epsilon":
            label = f"{method_label} eps={variant}"
        if kind == "horizon":
            label = f"{method_label} {variant}"
        row = Row(label, method, variant, nfe, aggregate(runs_k, columns, seeds) if runs_k else
                  {c.key: Cell(tasks_expected=len(c.tasks)) for c in columns} | {"average": Cell(
                      tasks_expected=sum(len(c.tasks) for c in published))})
        if p is not None and with_paper:
            for c in published:
                row.cells[c.key].paper_mean = _num(p[f"{c.key}_mean"])
                row.cells[c.key].paper_std = _num(p[f"{c.key}_std"])
            row.cells["average"].paper_mean = _num(p["average_mean"])
            row.cells["average"].paper_std = _num(p["average_std"])
            row.paper_average_printed = _num(p["average_mean"])
            row.paper_average_recomputed = recomputed_average(p, published)
        rows.append(row)
    _mark_best(rows, columns)
    return rows, columns


def _mark_best(rows: list[Row], columns: list[Column]) -> None:
    for key in [c.key for c in columns] + ["average"]:
        values = [r.cells[key].mean for r in rows if r.cells[key].mean is not None]
        if values:
            best = max(values)
            for r in rows:
                if r.cells[key].mean is not None and abs(r.cells[key].mean - best) < 1e-9:
                    r.cells[key].bold = True


SEED_PROTOCOLS = {"fresh": "fresh seeds at every evaluation (the references' protocol, eval.fresh_seeds true)",
                  "fixed": "the same seeds at every evaluation (eval.fresh_seeds false)"}


def mark_protocols(rows: list[Row]) -> str:
    """The caption's sentence on evaluation seeds; when cells differ, each cell names its own protocol."""
    used = sorted({p for r in rows for c in r.cells.values() if c.mean is not None for p in c.protocols})
    if len(used) == 1 and used[0] in SEED_PROTOCOLS:
        return f"Evaluation seeds: {SEED_PROTOCOLS[used[0]]}."
    for r in rows:
        for c in r.cells.values():
            c.protocol_note = "+".join(c.protocols) + " seeds" if c.protocols else ""
    return "Evaluation seeds differ between cells: each cell names its runs' (fresh: " \
           f"{SEED_PROTOCOLS['fresh']}; fixed: {SEED_PROTOCOLS['fixed']})." if used else ""


def _nfe_of_runs(runs: list[RunScore]) -> int:
    """The NFE the run recorded in its status.json when it started training; a folder from before it did is
    asked of its objective, which imports the method's code (and torch)."""
    recorded = rundir.read_status(runs[0].path).get("nfe")
    if recorded is not None:
        return int(recorded)
    cfg = rundir.read_config_dict(runs[0].path)
    return methods.get(cfg["method"]).build(cfg["objective"]).nfe


# Rounding alone moves the recomputed Average by at most ~0.14: groups printed to 0.1 (<= 0.05), the Average
# printed to 0.1 (<= 0.05), Adroit printed as integers (3 x 0.5 / 37 = 0.04).
AVERAGE_FLAG_TOLERANCE = 0.15


def flagged_averages(rows: list[Row]) -> list[str]:
    out = []
    for r in rows:
        if r.paper_average_printed is None:
            continue
        if abs(r.paper_average_printed - r.paper_average_recomputed) > AVERAGE_FLAG_TOLERANCE:
            out.append(f"{r.label}: the paper prints Average {r.paper_average_printed:.1f}, its group columns give "
                       f"{r.paper_average_recomputed:.1f}")
    return out


# -- rendering ------------------------------------------------------------------------------------------------
def _fmt(value: float | None, std: float | None, seeds: int = 2) -> str:
    """mean ± std over seeds; one seed has no spread to show, so it says n=1 instead of "± 0.0"."""
    if value is None:
        return "-"
    if seeds == 1:
        return f"{value:.1f} (n=1)"
    return f"{value:.1f} ± {std:.1f}" if std is not None else f"{value:.1f}"


def cell_text(cell: Cell, with_paper: bool, fmt: str) -> str:
    pm = "$\\pm$" if fmt == "latex" else "±"
    if cell.mean is None:
        text = NOT_EVALUATED if cell.not_evaluated else "-"
    elif cell.max_seeds == 1:
        text = _fmt(cell.mean, None, 1)
    else:
        text = f"{cell.mean:.1f}{pm}{cell.std:.1f}" if fmt == "latex" else _fmt(cell.mean, cell.std)
        if cell.bold:
            text = f"\\textbf{{{text}}}" if fmt == "latex" else f"**{text}**"
        if cell.tasks_present < cell.tasks_expected:
            text += f" ({cell.tasks_present}/{cell.tasks_expected} tasks)"
        if cell.missing_seeds:
            text += "†"
    if cell.mean is not None and cell.protocol_note:
        text += f" ({cell.protocol_note})"
    if with_paper and cell.paper_mean is not None:
        # a difference only where the cell covers the same tasks as the paper's
        diff = "" if cell.mean is None or cell.tasks_present < cell.tasks_expected \
            else f", {cell.mean - cell.paper_mean:+.1f}"
        ps = f"{cell.paper_mean:g}{pm}{cell.paper_std:g}" if cell.paper_std is not None else f"{cell.paper_mean:g}"
        text += f" [paper {ps}{diff}]"
    return text


def method_table_cells(rows: list[Row], columns: list[Column], with_paper: bool,
                       fmt: str = "markdown") -> tuple[list[str], list[list[str]]]:
    """The method table's headers and cell texts (the Markdown text also serves the results site)."""
    headers = ["Method", "NFE"] + [c.title for c in columns] + ["Average"]
    keys = [c.key for c in columns] + ["average"]
    return headers, [[r.label, r.nfe] + [cell_text(r.cells[k], with_paper, fmt) for k in keys] for r in rows]


def render(rows: list[Row], columns: list[Column], fmt: str, with_paper: bool, caption: str) -> str:
    headers, body = method_table_cells(rows, columns, with_paper, fmt)
    keys = [c.key for c in columns] + ["average"]
    if fmt == "markdown":
        lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
        lines += ["| " + " | ".join(row) + " |" for row in body]
        return "\n".join(lines) + "\n\n" + caption + "\n"
    if fmt == "csv":
        import io

        buf = io.StringIO()
        w = csv.writer(buf)
        paper_heads = [f"{k}_paper_{s}" for k in keys for s in ("mean", "std")] if with_paper else []
        w.writerow(["method", "variant", "nfe"] + [f"{k}_{s}" for k in keys for s in ("mean", "std", "tasks")]
                   + paper_heads)
        for r in rows:  # a one-seed cell has no std: left empty, not 0
            w.writerow([r.method, r.variant, r.nfe] + [x for k in keys for x in (
                "" if r.cells[k].mean is None else f"{r.cells[k].mean:.2f}",
                "" if r.cells[k].std is None or r.cells[k].max_seeds == 1 else f"{r.cells[k].std:.2f}",
                f"{r.cells[k].tasks_present}/{r.cells[k].tasks_expected}")]
                + ([("" if v is None else f"{v:g}") for k in keys for v in (r.cells[k].paper_mean,
                                                                          r.cells[k].paper_std)]
                   if with_paper else []))
        return buf.getvalue()
    if fmt == "latex":
        adroit = [c for c in columns if c.in_average and not c.key.startswith("mw_")]
        mw = [c for c in columns if c.key.startswith("mw_")]
        plugins = [c for c in columns if not c.in_average]
        plugin_head = f"\\multicolumn{{{len(plugins)}}}{{c}}{{Other tasks}} & " if plugins else ""
        spec = "@{}" + "c" * len(headers) + "@{}"
        lines = ["\\begin{table*}[ht]", "\\centering", "\\scriptsize", f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
                 "\\multirow{2}{*}{Methods} & \\multirow{2}{*}{NFE} & "
                 f"\\multicolumn{{{len(adroit)}}}{{c}}{{Adroit}} & \\multicolumn{{{len(mw)}}}{{c}}{{Meta-World}} & "
                 f"{plugin_head}\\multirow{{2}}{{*}}{{\\textbf{{Average}}}} \\\\",
                 " & & " + " & ".join(latex_escape(c.title) for c in columns) + " & \\\\ \\midrule"]
        for row in body:
            lines.append(" & ".join(latex_escape(x) for x in row) + " \\\\")
        lines += ["\\bottomrule", "\\end{tabular}", f"\\caption{{{latex_escape(caption)}}}", "\\end{table*}"]
        return "\n".join(lines) + "\n"
    raise UserError(f"unknown format {fmt!r}; allowed: markdown, latex, csv")


def caption_for(kind: str, runs: list[RunScore], score: str, rows: list[Row], with_paper: bool,
                note: str = "") -> str:
    """The caption; it also marks the cells' seed protocols when they differ (so call it before rendering).
    `note`: said after the first sentence (no_runs_note, when the table holds the paper's numbers alone)."""
    seeds = sorted({r.seed for r in runs})
    n_tasks = len({r.task for r in runs})
    parts = [f"Success rate (%), {kind} table: mean ± std over seeds {seeds} of each run's `{score}` score "
             f"from its evaluation log; {len(runs)} runs over {n_tasks} tasks." if runs
             else f"Success rate (%), {kind} table."] + ([note] if note else [])
    if any(r.cells[k].tasks_present < r.cells[k].tasks_expected for r in rows for k in r.cells
           if r.cells[k].mean is not None):
        parts.append("(k/n tasks): the cell covers only k of its n tasks.")
    if any(c.missing_seeds for r in rows for c in r.cells.values()):
        parts.append("†: some tasks lack seeds.")
    provenance = provenance_line(runs, mark_protocols(rows))
    if provenance:
        parts.append(provenance)
    if not_evaluated_line(runs):
        parts.append(not_evaluated_line(runs))
    if with_paper:
        parts.append("[paper x, d]: the published value and measured minus published.")
        parts += [f"Flag: {f}." for f in flagged_averages(rows)]
    return " ".join(parts)


def provenance_line(runs: list[RunScore], protocol: str | None = None) -> str:
    """How a set of runs' numbers were obtained, the sentences every results table's caption carries (the method
    tables, the grids, per task, `--stats`): the evaluation-seed protocol (eval.fresh_seeds), the episodes, and
    the stack each run recorded in its environment.json (device, versions, float32 precision, bf16 autocast). `protocol`: the
    seed sentence of a table that marks its cells' own protocols (mark_protocols) instead of runs_protocol_line."""
    seeds = runs_protocol_line(runs) if protocol is None else protocol
    environments = _environments(runs)
    # plugin tasks or simulator-free datasets alone: no Meta-World to name
    built_in = not runs or any(r.task in tasks.registry() for r in runs)
    return " ".join(p for p in (seeds, _episodes_line(runs), simulator_line(environments) if built_in else "",
                                plugin_line(environments), _environment_line(environments)) if p)


def _span(values: set[int]) -> str:
    return f"{min(values)}" if len(values) == 1 else f"{min(values)}-{max(values)}"


def _episodes_line(runs: list[RunScore]) -> str:
    """Episodes per logged evaluation and behind each run's score (pooled over the evaluations it averages)."""
    per_eval = {n for r in runs for n in r.episodes_per_evaluation}
    pooled = {r.episodes for r in runs if r.score is not None and r.episodes}
    parts = ([f"{_span(per_eval)} per evaluation"] if per_eval else []) + (
        [f"{_span(pooled)} behind each run's score"] if pooled else [])
    return f"Episodes: {', '.join(parts)}." if parts else ""


def _environments(runs: list[RunScore]) -> list[dict]:
    """The environment.json records of the runs that have a readable one."""
    import json

    records = []
    for r in runs:
        p = rundir.environment_file(r.path)
        if p.exists():
            try:
                records.append(json.loads(p.read_text()))
            except json.JSONDecodeError:
                continue
    return records


def simulator_line(environments: list[dict]) -> str:
    """Which Meta-World and MuJoCo our numbers come from, against the references' v2 on mujoco-py (docs/protocol.md,
    "Meta-World v3, not v2"): from the runs' environment.json records, else from the installed packages (a table
    of the paper's numbers alone, or runs from before environment.json existed)."""
    from omp_bench.core.stack import versions

    recorded = [e.get("versions", {}) for e in environments]
    stacks = {_simulator(v) for v in recorded if v.get("metaworld") and v.get("mujoco")} or {_simulator(versions())}
    return f"{' | '.join(sorted(stacks))}; the published numbers: v2 on mujoco-py."


def plugin_line(environments: list[dict]) -> str:
    """Where the plugin tasks' environments come from (environment.json's task_source): module, distribution."""
    sources = {}
    for e in environments:
        src = e.get("task_source")
        if src:
            where = f"{src['distribution']} {src['version']}" if src.get("distribution") else "no installed package"
            sources[src["task"]] = f"{src['task']} from {src['module']} ({where})"
    return ("Plugin tasks: " + " | ".join(sorted(sources.values())) + ".") if sources else ""


def _simulator(v: dict) -> str:
    """"Meta-World v3 on MuJoCo 3.3" from package versions: Meta-World's environments carry its major version
    (metaworld 3.x registers the -v3 tasks), MuJoCo is named by major.minor (the full versions are in the Stack)."""
    metaworld, mujoco = str(v.get("metaworld")), str(v.get("mujoco"))
    env = f"v{metaworld.split('.')[0]}" if metaworld[:1].isdigit() else f"metaworld {metaworld}"
    return f"Meta-World {env} on MuJoCo {'.'.join(mujoco.split('.')[:2])}"


def _environment_line(environments: list[dict]) -> str:
    from omp_bench.core.precision import describe

    stacks = set()
    for e in environments:
        v = e.get("versions", {})
        stacks.add(f"{e.get('device_name', e.get('device'))}; torch {v.get('torch')}, mujoco {v.get('mujoco')}, "
                   f"metaworld {v.get('metaworld')}, gymnasium-robotics {v.get('gymnasium-robotics')}; "
                   f"{describe(e.get('precision'))}")
    return ("Stack: " + " | ".join(sorted(stacks)) + ".") if stacks else ""


def no_runs_note(results: Path, with_paper: bool) -> str:
    """With the paper's numbers, a results folder that does not exist (a fresh clone) is no error: the table
    holds the paper's numbers alone, and this note says so ("": read the folder, which must then exist)."""
    if not with_paper or Path(results).exists():
        return ""
    return f"No runs of ours found (no results folder {results}): the paper's published numbers alone."


def make_table(results: Path, kind: str = "main", fmt: str = "markdown", with_paper: bool = False,
               score: str = "top5", experiment: str | None = None, seeds=None) -> str:
    note = no_runs_note(results, with_paper)
    runs = [] if note else collect(results, experiment, score)
    rows, columns = build_rows(kind, runs, with_paper, seeds)
    return render(rows, columns, fmt, with_paper, caption_for(kind, runs, score, rows, with_paper, note))


def grid_table(results: Path, grid: str, fmt: str = "markdown", score: str = "top5",
               experiment: str | None = None) -> str:
    """An ablation grid's runs (suites/ablations/<grid>.yaml): one row per method and variant, no paper numbers
    (the grids for the choices the paper leaves open have none)."""
    from omp_bench.sweep.sweeper import load_grid

    variants = list(load_grid(grid).variants)
    runs = [r for r in collect(results, experiment, score) if r.variant in variants]
    if not runs:
        raise UserError(f"no runs of grid {grid!r} under {results}; run `omp-bench run --grid {grid} ...` first")
    columns = columns_for(runs)
    order = {m: i for i, m in enumerate(METHOD_DISPLAY)}
    keys = sorted({(r.method, r.variant) for r in runs}, key=lambda k: (order.get(k[0], 99), variants.index(k[1])))
    rows = []
    for method, variant in keys:
        runs_k = [r for r in runs if (r.method, r.variant) == (method, variant)]
        rows.append(Row(f"{METHOD_DISPLAY.get(method, method)} {variant}", method, variant,
                        str(_nfe_of_runs(runs_k)), aggregate(runs_k, columns)))
    _mark_best(rows, columns)
    return render(rows, columns, fmt, False, caption_for(f"{grid} grid", runs, score, rows, False))


def per_task_table(results: Path, score: str = "top5", experiment: str | None = None, fmt: str = "markdown") -> str:
    """Every task (rows) x method/variant (columns): mean ± std over seeds (n seeds); a one-seed cell shows its
    run's score with the Wilson 95% interval of the episodes behind it."""
    headers, rows, caption = per_task_cells(collect(results, experiment, score), score)
    return table_text(headers, rows, fmt, caption)


def per_task_cells(runs: list[RunScore], score: str) -> tuple[list[str], list[list[str]], str]:
    """The per-task table's headers, rows of cell text and caption (rendered by table_text and the results site)."""
    keys = sorted({(r.method, r.variant) for r in runs})
    heads = [f"{METHOD_DISPLAY.get(m, m)}{' ' + v if v else ''}" for m, v in keys]

    def cell(task: str, key) -> str:
        own = [r for r in runs if (r.method, r.variant) == key and r.task == task]
        scored = [r for r in own if r.score is not None]
        if not scored:
            return NOT_EVALUATED if own and not any(r.evaluated for r in own) else "-"
        values = [100 * r.score for r in scored]
        if len(scored) > 1:
            return f"{np.mean(values):.1f} ± {np.std(values):.1f} (n={len(scored)})"
        (r,) = scored
        if not r.episodes:
            return _fmt(values[0], None, 1)
        low, high = scoring.wilson_interval(r.successes, r.episodes)
        return f"{values[0]:.1f} [{100 * low:.0f}, {100 * high:.0f}] (n=1, {r.episodes} ep.)"

    task_names = sorted({r.task for r in runs})
    rows = [[t] + [cell(t, k) for k in keys] for t in task_names]
    caption = (f"Per-task success (%), `{score}` score: mean ± std over n seeds; a one-seed cell: the score "
               "[Wilson 95% interval] over the episodes behind it (pooled over the evaluations the score averages, "
               "which the selection of top-k and last-k makes dependent, so for them the interval is indicative). "
               + " ".join(p for p in (provenance_line(runs), not_evaluated_line(runs, hint=False)) if p))
    return ["Task"] + heads, rows, caption


def runs_protocol_line(runs: list[RunScore]) -> str:
    """The evaluation-seed protocol of a set of runs, in one sentence (a table without cells to mark)."""
    used = sorted({r.seed_protocol for r in runs if r.evaluations})
    if len(used) == 1 and used[0] in SEED_PROTOCOLS:
        return f"Evaluation seeds: {SEED_PROTOCOLS[used[0]]}."
    return f"Evaluation seeds differ between runs ({', '.join(used)})." if used else ""


def memory_table(path: Path, fmt: str = "markdown") -> str:
    """The profiler's memory JSON beside the paper's training-memory table."""
    import json

    if not Path(path).exists():
        raise UserError(f"missing file: {path}; run `omp-bench bench memory` first")
    data = json.loads(Path(path).read_text())
    head = data["header"]
    key = "peak_allocated_mb" if data["rows"] and data["rows"][0].get("peak_allocated_mb") is not None \
        else "peak_rss_above_baseline_mb"
    by = {}
    for r in data["rows"]:
        by.setdefault((r["task"], r["points"], r["horizon"]), {})[r["method"]] = r
    paper = {(r["task"], int(r["point_cloud_points"]), int(r["prediction_horizon"])): r
             for r in read_paper_csv("training_memory.csv")}
    heads = ["Task", "Points", "Horizon", "method", "peak (MB)", "saved for backward (MB)", "step (s)",
             "paper (GB, RTX 4090)"]
    rows = []
    for (task, pts, hor), methods_ in sorted(by.items()):
        p = paper.get((task, pts, hor))
        for m, r in methods_.items():
            pv = "-"
            if p is not None and m.startswith("omp-jvp"):
                pv = p["omp_jvp_gb"]
            elif p is not None and m.startswith("omp-dde"):
                pv = p["omp_dde_gb"]
            rows.append([task, str(pts), str(hor), m, f"{r[key]:.0f}", f"{r['saved_for_backward_mb']:.0f}",
                         f"{r['step_seconds']:.2f}", str(pv)])
    h = ", ".join(f"{k}: {v}" for k, v in head.items())
    return table_text(heads, rows, fmt, f"Training memory of one step ({h}); peak = `{key}`.")
