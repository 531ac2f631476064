"""The results site of one experiment: `omp-bench report --experiment E --out site/` writes a static, self-contained
folder (open site/index.html from disk: no server, no network) with the paper-layout table beside the published
numbers, the sortable per-task table, the `--stats` section and its figures, learning and loss curves, and one page
per run (config and its difference from the profile, environment, evaluations, top-5 checkpoints, rollout videos).

Every number comes from the functions the tables and figures already use (tables, stats, stats_plots, figures):
the site only lays them out. Pages are Jinja2 templates (package data in report/templates/). Curves are Plotly
figures, drawn by the plotly.min.js that the `plotly` wheel ships (copied into site/assets/, so the page works
offline and from a file:// URL) from figure JSON written here by hand: the Python figure API is not needed, and
hover, zoom and legend toggling come with the script. The rliable statistics figures are the PNGs `omp-bench plot`
draws, recomputed only when the scores behind them change, so re-running the report on a growing sweep is cheap.
"""
from __future__ import annotations

import hashlib
import html
import json
import re
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources as importlib_resources
from pathlib import Path

import numpy as np

from omp_bench.core import preflight, rundir, store
from omp_bench.core.errors import UserError
from omp_bench.report import figures, stats, stats_plots, tables

TEMPLATES = "templates"
ASSETS = "assets"
STATIC_FILES = ("site.css", "site.js")  # from the templates folder into site/assets/
LOSS_POINTS = 400  # a loss curve is thinned to at most this many points (a long run logs thousands)
# what a re-run reads back instead of recomputing, inside the site folder
FIGURE_KEY = ".cache/stats.json"  # the statistics (tables, PNGs, colours) and the scores they came from
PROFILE_CACHE = ".cache/profile-configs.json"  # what each run's profile resolves to (ProfileConfigs)


@dataclass
class Video:
    src: str  # relative to the page
    title: str
    success: bool | None  # None: the outcome is not recorded


@dataclass
class RunView:
    """One run as the site shows it."""
    key: rundir.RunKey
    score: tables.RunScore
    status: dict
    videos: list[Video] = field(default_factory=list)

    @property
    def label(self) -> str:
        return stats.method_label(self.key.method, self.key.variant)

    @property
    def ident(self) -> str:
        return "__".join(self.key.parts)

    @property
    def page(self) -> str:
        return f"runs/{self.ident}.html"


# -- building -------------------------------------------------------------------------------------------------
def build(results: Path, experiment: str, out: Path, score: str = "top5", reps: int = stats.DEFAULT_REPS,
          seed: int = 0, command: str = "", stats_every: float = 0.0) -> Path:
    """Write the site of results/experiment into out; returns out/index.html. `stats_every`: keep the statistics
    of an earlier build, marked as such, until they are this many seconds old (0: recompute on any change)."""
    from omp_bench.report.scoring import scorer

    scorer(score)
    out = preflight.folder_path(Path(out), "--out")
    runs = tables.collect(results, experiment, score)
    if not runs:
        raise UserError(f"no run folders under {Path(results) / experiment}; start the sweep first "
                        f"(omp-bench run ... --experiment {experiment})")
    out.mkdir(parents=True, exist_ok=True)
    _copy_assets(out)
    views = []
    for r in runs:
        key = rundir.RunKey(r.method, r.variant, r.task, r.seed)
        views.append(RunView(key, r, rundir.read_status(r.path)))
        views[-1].videos = _videos(views[-1], out)
    env = _jinja()
    common = {"experiment": experiment, "generated": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "command": command,
              "score": score}
    index = _index_context(results, experiment, out, runs, views, score, reps, seed, stats_every)
    profiles = ProfileConfigs(out / PROFILE_CACHE)
    for v in views:
        _write(out / v.page, env.get_template("run.html").render(
            **common, root="../", run=v, **_run_context(v, profiles, index["stats"]["colors"].get(v.label))))
    profiles.save()
    _write(out / "index.html", env.get_template("index.html").render(**common, root="", **index))
    return out / "index.html"


def _index_context(results, experiment, out, runs, views, score, reps, seed, stats_every) -> dict:
    rows, columns = tables.build_rows("main", runs, with_paper=True)
    caption = tables.caption_for("main", runs, score, rows, True)  # marks the cells' seed protocols: before cells
    head, body = tables.method_table_cells(rows, columns, True)
    task_head, task_rows, task_caption = tables.per_task_cells(runs, score)
    labels = sorted({v.label for v in views})
    section = _statistics(results, experiment, out, runs, score, reps, seed, stats_every)
    colors = section["colors"]
    states = Counter(v.status.get("state", "queued") for v in views)
    return {"provenance": tables.provenance_line(runs), "states": states, "runs": views,
            "main_table": (head, body, caption), "task_table": (task_head, task_rows, task_caption),
            "stats": section, "methods": labels, "tasks": sorted({r.task for r in runs}),
            "curves": _success_figures(runs, colors), "losses": _loss_figures(views, colors)}


def _write(path: Path, text: str) -> None:
    store.atomic_write_text(_mkdir(path), text)


def _mkdir(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _jinja():
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("omp_bench.report", TEMPLATES),
                             autoescape=jinja2.select_autoescape(["html"]), undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True)
    env.filters["cell"] = cell_html
    env.filters["text"] = text_html
    env.filters["tojson_script"] = lambda obj: _markup(json.dumps(obj).replace("</", "<\\/"))
    return env


def _markup(text: str):
    from markupsafe import Markup

    return Markup(text)


def text_html(text: str):
    """Markdown-flavoured text (**bold**, `code`: the tables' cells and captions) as HTML, the rest escaped."""
    s = html.escape(str(text), quote=False)
    s = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", s)
    return _markup(re.sub(r"`([^`]*)`", r"<code>\1</code>", s))


def cell_html(text: str):
    """A table cell as HTML (text_html); the published value of a `--paper` cell ([paper x, d]) goes on a line of
    its own, under the measured one."""
    safe = str(text_html(text))  # a plain str: re.sub joins with its input's type, and Markup.join escapes
    return _markup(re.sub(r" ?\[paper ([^\]]*)\]", r'<span class="paper">paper \1</span>', safe))


def _copy_assets(out: Path) -> None:
    """Plotly's script from the plotly wheel and the site's CSS/JS, copied when missing or changed."""
    folder = out / ASSETS
    folder.mkdir(parents=True, exist_ok=True)
    sources = [importlib_resources.files("plotly") / "package_data" / "plotly.min.js"]
    sources += [importlib_resources.files("omp_bench.report") / TEMPLATES / name for name in STATIC_FILES]
    for src in sources:
        with importlib_resources.as_file(src) as path:
            _copy_if_changed(path, folder / path.name)


def _copy_if_changed(src: Path, dst: Path) -> None:
    """Copy (keeping the modification time) unless dst already has src's size and time: a re-run copies nothing
    it copied before. Through a temporary name, so a reader never sees half a file."""
    s = src.stat()
    if dst.exists() and dst.stat().st_size == s.st_size and int(dst.stat().st_mtime) == int(s.st_mtime):
        return
    with store.replacing(dst, needed=lambda: s.st_size) as tmp:  # a full disk: one line, no temporary left
        shutil.copy2(src, tmp)


# -- statistics -----------------------------------------------------------------------------------------------
def _statistics(results, experiment, out, runs, score, reps, seed, stats_every: float = 0.0) -> dict:
    """The --stats tables, the three rliable figures and the methods' colours (seaborn's, as in the figures),
    recomputed only when the scores behind them changed (a re-run imports neither rliable nor seaborn), and then
    only when the last computation is older than `stats_every` seconds: the bootstrap of a 100-run experiment
    takes minutes of CPU (docs/results.md), and a sweep changes some score at almost every rebuild."""
    settings = [score, reps, seed]
    key = hashlib.sha256(json.dumps([settings, sorted(
        (r.method, r.variant, r.task, r.seed, r.score, r.successes, r.episodes, r.seed_protocol) for r in runs),
        tables.provenance_line(runs)]).encode()).hexdigest()
    folder = out / "figures"
    cached = store.read_json_or_empty(out / FIGURE_KEY)
    labels = sorted({stats.method_label(r.method, r.variant) for r in runs})
    if cached.get("key") == key:
        return cached["stats"]
    if (cached.get("settings") == settings and time.time() - cached.get("time", 0) < stats_every
            and set(labels) <= set(cached["stats"]["colors"])):
        when = time.strftime("%H:%M:%S", time.localtime(cached["time"]))
        return {**cached["stats"], "note": cached["stats"]["note"] + (
            f"These statistics are from {when}, when {cached.get('scored', '?')} runs had a score; scores have "
            f"changed since, and the statistics are recomputed at most every {stats_every:g} s (--stats-every).")}
    colors = stats_plots.method_colors(labels)
    record = {"key": key, "settings": settings, "time": time.time(),
              "scored": sum(r.score is not None for r in runs)}
    if not any(r.score is not None for r in runs):
        section = {"tables": [], "figures": [], "note": f"No run has a {score!r} score yet.", "colors": colors}
        store.atomic_write_json(_mkdir(out / FIGURE_KEY), {**record, "stats": section})
        return section
    aggs, imps = stats.aggregates(runs, reps, seed), stats.improvements(runs, reps, seed)
    section = {"tables": stats.stats_tables(aggs, imps, score, reps, seed, tables.provenance_line(runs)),
               "figures": [], "note": "", "colors": colors}
    given = {"intervals": {"aggs": aggs}, "profiles": {}, "improvement": {"imps": imps}}  # no second bootstrap
    for kind, draw in stats_plots.KINDS.items():
        try:
            paths = draw(results, folder, experiment, score, reps, seed, runs=runs, **given[kind])
        except UserError as exc:  # e.g. the probability of improvement with one method
            section["note"] += f"{kind}: {exc}. "
            continue
        section["figures"] += [f"figures/{p.name}" for p in paths if p.suffix == ".png"]
    store.atomic_write_json(_mkdir(out / FIGURE_KEY), {**record, "stats": section})
    return section


# -- curves ---------------------------------------------------------------------------------------------------
def _rgba(hex_color: str, alpha: float) -> str:
    r, g, b = (int(hex_color[i:i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r},{g},{b},{alpha})"


def _layout(title: str, x: str, y: str, y_range=None) -> dict:
    return {"title": {"text": title, "font": {"size": 13}, "x": 0.01, "xanchor": "left"},  # clear of the modebar
            "xaxis": {"title": {"text": x}},
            "yaxis": {"title": {"text": y}, **({"range": y_range} if y_range else {})},
            "margin": {"l": 50, "r": 10, "t": 40, "b": 40}, "height": 300, "hovermode": "x unified",
            "legend": {"orientation": "h", "y": -0.25, "font": {"size": 10}}}


def _success_figures(runs, colors: dict[str, str]) -> list[dict]:
    """Per task: each method's mean success over seeds against epoch, with the std over seeds shaded."""
    out = []
    for task, curves in figures.success_curves(runs).items():
        data = []
        for c in curves:
            color, x = colors.get(c.label, "#1f77b4"), list(c.epochs)
            group = c.label
            if c.seeds > 1:
                data.append({"x": x, "y": _finite(c.mean + c.std), "mode": "lines", "line": {"width": 0},
                             "legendgroup": group, "showlegend": False, "hoverinfo": "skip"})
                data.append({"x": x, "y": _finite(c.mean - c.std), "mode": "lines", "line": {"width": 0},
                             "fill": "tonexty", "fillcolor": _rgba(color, 0.2), "legendgroup": group,
                             "showlegend": False, "hoverinfo": "skip"})
            data.append({"x": x, "y": _finite(c.mean), "mode": "lines+markers", "name": f"{c.label} ({c.seeds} "
                         f"seed{'s' if c.seeds > 1 else ''})", "legendgroup": group, "line": {"color": color},
                         "hovertemplate": "%{y:.1f}%"})
        out.append({"id": f"curve-{task}", "data": data,
                    "layout": _layout(task, "epoch", "success (%), mean ± std over seeds", [-5, 105])})
    return out


def _finite(values) -> list:
    return [None if not np.isfinite(v) else round(float(v), 3) for v in values]


def _loss_figures(views: list[RunView], colors: dict[str, str]) -> list[dict]:
    """Per task: every run's training loss (train.jsonl) against step, thinned to LOSS_POINTS points."""
    by_task: dict[str, list] = {}
    for v in views:
        trace = _loss_trace(v, colors.get(v.label))
        if trace:
            by_task.setdefault(v.key.task, []).append(trace)
    return [_loss_figure(f"loss-{task}", task, data) for task, data in sorted(by_task.items())]


def _loss_figure(ident: str, title: str, data: list) -> dict:
    return {"id": ident, "data": data, "layout": {**_layout(title, "step", "training loss"), "hovermode": "closest"}}


def _loss_trace(view: RunView, color: str | None) -> dict | None:
    """A run's training loss (train.jsonl) against step, thinned to LOSS_POINTS points; None before its first."""
    log = [r for r in store.read_jsonl(rundir.train_log(view.score.path)) if "loss" in r and "step" in r]
    if not log:
        return None
    log = log[::max(1, len(log) // LOSS_POINTS)]
    return {"x": [r["step"] for r in log], "y": [round(float(r["loss"]), 5) for r in log], "mode": "lines",
            "name": f"{view.label} seed {view.key.seed}", "line": {"color": color, "width": 1.5},
            "hovertemplate": "step %{x}: %{y:.4g}"}


def _run_figures(view: RunView, evaluations: list[dict], color: str | None) -> list[dict]:
    """One run's success at each evaluation and its training loss."""
    out = []
    if evaluations:
        out.append({"id": "run-success", "data": [{
            "x": [e["epoch"] for e in evaluations], "y": [round(100 * e["success_rate"], 2) for e in evaluations],
            "mode": "lines+markers", "name": "success", "line": {"color": color},
            "hovertemplate": "epoch %{x}: %{y:.1f}%"}],
            "layout": _layout("success at each evaluation", "epoch", "success (%)", [-5, 105])})
    loss = _loss_trace(view, color)
    if loss:
        out.append(_loss_figure("run-loss", "training loss", [loss]))
    return out


# -- one run --------------------------------------------------------------------------------------------------
_EVAL_VIDEO = re.compile(r"epoch(\d+)-seed(\d+)\.mp4$")
_REEVAL_VIDEO = re.compile(r"reeval-(\w+?)(?:-epoch(\d+))?-seed(\d+)\.mp4$")


def _videos(view: RunView, out: Path) -> list[Video]:
    """The run's rollout videos copied into the site, a success and a failure first, then by epoch."""
    run_dir = view.score.path
    outcome = {}  # (epoch or checkpoint, seed) -> success
    for e in rundir.evaluations(run_dir):
        for s, r in zip(e.get("seeds", []), e.get("per_episode", [])):
            outcome[(int(e["epoch"]), int(s))] = r > 0
    found = []
    for p in sorted((run_dir / rundir.VIDEOS).glob("epoch*-seed*.mp4")):
        m = _EVAL_VIDEO.search(p.name)
        if m:
            epoch, s = int(m.group(1)), int(m.group(2))
            found.append((p, f"training evaluation, epoch {epoch}, seed {s}", outcome.get((epoch, s)), epoch))
    for p in sorted(run_dir.glob("reeval-*-seed*.mp4")):
        m = _REEVAL_VIDEO.search(p.name)
        if m:
            found.append((p, _reeval_title(m), _reeval_outcome(run_dir, m), 10 ** 9))
    if not found:
        return []
    first = [next((f for f in found if f[2] is True), None), next((f for f in found if f[2] is False), None)]
    ordered = [f for f in first if f] + [f for f in found if f not in first]
    videos = []
    for p, title, success, _ in ordered:
        rel = f"videos/{view.ident}/{p.name}"
        _copy_if_changed(p, out / rel)
        videos.append(Video(f"../{rel}", title, success))
    return videos


def _reeval_title(m: re.Match) -> str:
    where = f", checkpoint of epoch {int(m.group(2))}" if m.group(2) else ""
    return f"re-evaluation of the {m.group(1)} checkpoint{where}, seed {m.group(3)}"


def _reeval_outcome(run_dir: Path, m: re.Match) -> bool | None:
    data = store.read_json_or_empty(rundir.reeval_file(run_dir, m.group(1)))
    seeds = data.get("seeds", [])
    records = data.get("checkpoints") or [data]
    for rec in records:
        if m.group(2) and int(rec.get("checkpoint_epoch", -1)) != int(m.group(2)):
            continue
        per_episode = rec.get("per_episode", [])
        if int(m.group(3)) in seeds and seeds.index(int(m.group(3))) < len(per_episode):
            return per_episode[seeds.index(int(m.group(3)))] > 0
    return None


def _run_context(view: RunView, profiles: ProfileConfigs, color: str | None) -> dict:
    import yaml

    from omp_bench.core.precision import describe
    from omp_bench.run import topk

    run_dir = view.score.path
    cfg = rundir.read_config_dict(run_dir)
    evaluations = rundir.evaluations(run_dir)
    environment = store.read_json_or_empty(rundir.environment_file(run_dir))
    reeval = store.read_json_or_empty(rundir.reeval_file(run_dir, "top5"))
    fresh = {int(c["checkpoint_epoch"]): c["success_rate"] for c in reeval.get("checkpoints", [])}
    top = [{"epoch": e, "success": s, "fresh": fresh.get(e),
            "file": str(rundir.top_checkpoint_file(run_dir, e).relative_to(run_dir))}
           for s, e in topk.ranked(run_dir)[:5]]
    return {"config_yaml": yaml.safe_dump(cfg, sort_keys=False), "config_diff": config_difference(cfg, profiles),
            "profile": cfg.get("profile", "?"),
            "environment": environment, "precision": describe(environment.get("precision")),
            "evaluations": evaluations, "figures": _run_figures(view, evaluations, color), "top": top,
            "reeval": reeval,
            "run_path": str(run_dir), "provenance": tables.provenance_line([view.score]),
            "error": rundir.error_log(run_dir).read_text()[-4000:] if rundir.error_log(run_dir).exists() else ""}


def _flatten(d: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


@lru_cache(maxsize=1)
def _code_stamp() -> list:
    """The files that decide what a profile resolves to (config, the methods and their objectives' settings): a
    change to one of them invalidates the cached profile configs."""
    root = Path(__file__).resolve().parents[1]
    files = [root / "core" / "config.py", *sorted((root / "methods").glob("*.py"))]
    return [[f.name, f.stat().st_mtime_ns, f.stat().st_size] for f in files if f.exists()]


class ProfileConfigs:
    """What each (method, task, profile) resolves to with no override, kept in the site folder (PROFILE_CACHE)
    with the profile's own settings and the code stamp it came from: resolving imports the method's objective (and
    torch), which a re-run of the report should not pay for every time."""

    def __init__(self, path: Path):
        self.path = path
        self.entries = store.read_json_or_empty(path)
        self.changed = False

    def get(self, method: str, task: str, seed: int, profile: str, dataset: str | None = None) -> dict:
        """`dataset`: the run is that dataset's, trained without a simulator (its task a label), which the
        profile's defaults take as given: they are what the run is compared with."""
        from omp_bench.core import config

        layers = json.dumps([config.load_profile(profile), _code_stamp()], sort_keys=True, default=str)
        key = f"{method} {task} {profile}" + (f" {dataset}" if dataset else "")
        entry = self.entries.get(key)
        from omp_bench.methods import registry

        # a plugin's settings live in its own code, outside the code stamp: resolved afresh
        if entry is None or entry["layers"] != layers or not registry.is_built_in(method):
            given = {"data": {"dataset": dataset}, "eval": {"enabled": False}} if dataset else None
            entry = {"layers": layers, "config": config.resolve(method, task, 0, profile, given).to_dict()}
            self.entries[key] = entry
            self.changed = True
        return {**entry["config"], "seed": seed}

    def save(self) -> None:
        if self.changed:
            store.atomic_write_json(_mkdir(self.path), self.entries)


_ABSENT = object()


def config_difference(cfg: dict, profiles: ProfileConfigs) -> dict:
    """The run's settings that differ from what its profile gives (its --set overrides, its grid variant):
    {"rows": [(setting, run value, profile value)], "note": why there is no comparison, or ""}."""
    from omp_bench.core import config

    try:
        label = config.is_dataset_label(cfg["task"], cfg)
        base = profiles.get(cfg["method"], cfg["task"], int(cfg["seed"]), str(cfg["profile"]),
                            cfg["data"]["dataset"] if label else None)
    except (UserError, KeyError, ValueError) as exc:
        return {"rows": [], "note": f"the profile's defaults are not available here ({exc})"}
    run, default = _flatten(cfg), _flatten(base)
    keys = sorted(set(run) | set(default))
    shown = lambda v: "-" if v is _ABSENT else json.dumps(v)  # noqa: E731 (null, true, [32, 64]: as in YAML)
    return {"rows": [(k, shown(run.get(k, _ABSENT)), shown(default.get(k, _ABSENT))) for k in keys
                     if run.get(k, _ABSENT) != default.get(k, _ABSENT)], "note": ""}


# -- watching -------------------------------------------------------------------------------------------------
def experiment_stamp(results: Path, experiment: str) -> tuple:
    """What changes when a run writes anything the site shows: the newest modification time and the file count."""
    newest, count = 0.0, 0
    for p in (Path(results) / experiment).rglob("*"):
        if p.suffix in (".jsonl", ".json", ".yaml", ".mp4", ".log") or p.parent.name == rundir.TOP:
            count += 1
            newest = max(newest, p.stat().st_mtime)
    return newest, count


def watch(results: Path, experiment: str, out: Path, every: float, report=print, **kw) -> None:
    """Rebuild whenever the experiment's files change, checking every `every` seconds, until interrupted."""
    stamp = None
    while True:
        now = experiment_stamp(results, experiment)
        if now != stamp:
            t0 = time.time()
            index = build(results, experiment, out, **kw)
            report(f"wrote {index} in {time.time() - t0:.1f} s")
            stamp = now
        time.sleep(every)
