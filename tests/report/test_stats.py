"""Aggregate statistics (rliable) against values computed here by hand, partial sweeps, Wilson intervals and the
--stats section in every format. Runs are synthetic results folders (config.yaml + eval.jsonl), scored as the
tables score them."""
import csv
import io
import json
import math
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from omp_bench.cli import app
from omp_bench.core.store import atomic_write_yaml
from omp_bench.report import stats, tables
from omp_bench.report.tables import RunScore

# seeds x tasks success rates of two methods on two tasks (hand-built: ties, a spread, a clear winner)
X = np.array([[0.9, 0.2], [0.7, 0.4], [0.8, 0.4]])
Y = np.array([[0.6, 0.4], [0.7, 0.1], [0.5, 0.3]])
TASKS = ("metaworld-reach", "metaworld-door-open")


def runs_of(label_method: str, scores: np.ndarray, tasks=TASKS, seeds=(0, 1, 2)) -> list[RunScore]:
    return [RunScore(label_method, "", t, s, float(scores[i, j]), 1, None)
            for i, s in enumerate(seeds) for j, t in enumerate(tasks)]


def iqm_by_hand(m: np.ndarray) -> float:
    """25% trimmed mean of all runs x tasks scores: drop the lowest and highest quarter, average the rest."""
    flat = np.sort(m.ravel())
    k = int(math.floor(0.25 * flat.size))
    return float(flat[k:flat.size - k].mean())


def test_iqm_mean_median_and_optimality_gap_match_hand_computation():
    point = stats.aggregate_metrics(X)
    assert point[0] == pytest.approx(iqm_by_hand(X))  # IQM of 6 values: the middle 4 (floor(1.5) = 1 each side)
    assert point[0] == pytest.approx(np.mean([0.4, 0.4, 0.7, 0.8]))
    assert point[1] == pytest.approx(np.mean([np.mean(X[:, 0]), np.mean(X[:, 1])]))
    assert point[2] == pytest.approx(np.median(X.mean(axis=0)))
    assert point[3] == pytest.approx(1 - X.mean())


# seeds x tasks success rates on three tasks whose means are skewed (0.1, 0.2, 0.9): their mean (0.4) and median
# (0.2) differ, as two tasks' mean and median never do
SKEWED = np.array([[0.1, 0.2, 0.9], [0.0, 0.3, 1.0], [0.2, 0.1, 0.8]])


def test_mean_and_median_of_skewed_per_task_means_match_hand_values():
    iqm, mean, median, gap = stats.aggregate_metrics(SKEWED)
    # IQM: 9 values sorted 0, .1, .1, .2, .2, .3, .8, .9, 1; floor(9 / 4) = 2 dropped each side, the middle 5 kept
    assert iqm == pytest.approx((0.1 + 0.2 + 0.2 + 0.3 + 0.8) / 5)
    assert mean == pytest.approx((0.1 + 0.2 + 0.9) / 3)
    assert median == pytest.approx(0.2)
    assert gap == pytest.approx(1 - 0.4)


def test_stratified_bootstrap_interval_matches_an_independent_resampling():
    """Seed the global RNG as stats.seeded does and resample runs within each task by hand: same percentiles."""
    reps = 300
    (agg,) = [a for a in stats.aggregates(runs_of("omp-dde", X), reps=reps, seed=7) if a.group == stats.SUITE]
    m = agg.block.scores  # the block's tasks are in name order: door-open, reach
    assert agg.block.tasks == tuple(sorted(TASKS)) and np.array_equal(m, X[:, ::-1])
    rng = np.random.RandomState(7)
    cols = np.arange(m.shape[1])
    iqms = []
    for _ in range(reps):
        rows = rng.choice(m.shape[0], m.shape, replace=True)  # a run index for every (run, task) cell
        iqms.append(iqm_by_hand(m[rows, cols]))
    low, high = np.percentile(iqms, [2.5, 97.5])
    assert (agg.low["IQM"], agg.high["IQM"]) == pytest.approx((low, high))
    assert agg.low["IQM"] <= agg.point["IQM"] <= agg.high["IQM"]
    # a fixed seed gives the same interval again, and does not disturb the caller's numpy RNG
    np.random.seed(123)
    expected_next = np.random.RandomState(123).rand()
    again = [a for a in stats.aggregates(runs_of("omp-dde", X), reps=reps, seed=7) if a.group == stats.SUITE][0]
    assert again.low == agg.low and again.high == agg.high
    assert np.random.rand() == expected_next


def p_improvement_by_hand(x: np.ndarray, y: np.ndarray) -> float:
    """Per task: pairs (run of X, run of Y) with X above, ties one half, over all pairs; then the task mean."""
    per_task = []
    for t in range(x.shape[1]):
        wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in x[:, t] for b in y[:, t])
        per_task.append(wins / (x.shape[0] * y.shape[0]))
    return float(np.mean(per_task))


def test_probability_of_improvement_for_both_orders():
    runs = runs_of("omp-dde", X) + runs_of("mp1", Y)
    imps = {(i.x, i.y): i for i in stats.improvements(runs, reps=200, seed=0)}
    assert set(imps) == {("MP1", "OMP-DDE"), ("OMP-DDE", "MP1")}
    p = p_improvement_by_hand(X, Y)
    assert p == pytest.approx((8.5 / 9 + 6 / 9) / 2)  # reach: 8 wins + 1 tie; door-open: 5 wins + 2 ties
    assert imps[("OMP-DDE", "MP1")].point == pytest.approx(p)
    assert imps[("MP1", "OMP-DDE")].point == pytest.approx(p_improvement_by_hand(Y, X))
    fwd, rev = imps[("OMP-DDE", "MP1")], imps[("MP1", "OMP-DDE")]
    assert (rev.low, rev.high) == pytest.approx((1 - fwd.high, 1 - fwd.low))
    assert 0 <= fwd.low <= fwd.point <= fwd.high <= 1
    assert fwd.tasks == tuple(sorted(TASKS)) and (fwd.runs_x, fwd.runs_y) == (3, 3)


def test_partial_sweep_uses_the_largest_complete_block_and_says_what_it_left_out():
    runs = runs_of("omp-dde", X)  # reach and door-open with seeds 0, 1, 2
    runs.append(RunScore("omp-dde", "", "metaworld-drawer-close", 0, 1.0, 1, None))  # one seed only
    runs.append(RunScore("omp-dde", "", "metaworld-window-open", 0, None, 0, None))  # not evaluated yet
    block = stats.complete_block(runs)
    assert block.tasks == tuple(sorted(TASKS)) and block.seeds == (0, 1, 2)  # 6 runs beat 3 tasks x 1 seed
    assert block.left_out == ("metaworld-drawer-close seed 0", "metaworld-window-open seed 0 (no score yet)")
    aggs = {a.group: a for a in stats.aggregates(runs, reps=100)}
    assert set(aggs) == {stats.SUITE, "Easy (21)"}  # no Adroit, Medium, Hard or Very Hard run: no row
    assert aggs[stats.SUITE].tasks_expected == 4 and aggs[stats.SUITE].block.runs == 6
    text = stats.render(list(aggs.values()), [], "markdown", "top5", 100, 0)
    assert "| OMP-DDE | All tasks | 6 | 2/4 | 0,1,2 |" in text
    assert "OMP-DDE: metaworld-drawer-close seed 0" in text
    # a sweep of one task and one seed still gives a (degenerate) block, not an error
    one = stats.complete_block([RunScore("mp1", "", "metaworld-reach", 0, 0.5, 1, None)])
    assert one.scores.shape == (1, 1)


def test_wilson_interval_matches_the_closed_form():
    k, n, z = 17, 20, 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert stats.wilson_interval(k, n) == pytest.approx((centre - half, centre + half))
    low, high = stats.wilson_interval(0, 10)
    assert low == pytest.approx(0.0, abs=1e-12) and 0.25 < high < 0.35  # 0/10 is not "certainly 0%"


# -- the results folder through the command line ----------------------------------------------------------------
def make_run(root, method, task, seed, rates, episodes=10):
    from omp_bench.core.config import resolve

    d = root / "exp" / method / task / f"seed{seed}"
    d.mkdir(parents=True)
    cfg = resolve(method, task, seed, "smoke")
    atomic_write_yaml(d / "config.yaml", {"config_hash": cfg.config_hash(), "config": cfg.to_dict()})
    with open(d / "eval.jsonl", "w") as f:
        for i, r in enumerate(rates):
            f.write(json.dumps({"epoch": i, "success_rate": r, "episodes": episodes,
                                "successes": r * episodes}) + "\n")
    return d


@pytest.fixture()
def results(tmp_path):
    for j, task in enumerate(TASKS):
        for i, seed in enumerate((0, 1, 2)):
            make_run(tmp_path, "omp-dde", task, seed, [0.0, X[i, j]])
            make_run(tmp_path, "mp1", task, seed, [0.0, Y[i, j]])
    make_run(tmp_path, "dp3", "metaworld-reach", 0, [0.0, 0.6])
    return tmp_path


def test_table_stats_in_all_three_formats(results):
    runner = CliRunner()
    base = ["table", "--results", str(results), "--experiment", "exp", "--score", "last", "--stats",
            "--reps", "200"]
    md = runner.invoke(app, base)
    assert md.exit_code == 0, md.output
    assert "| Method | Group | Runs | Tasks | Seeds | IQM | Mean | Median | Optimality gap |" in md.output
    expected_iqm = f"{100 * iqm_by_hand(X):.1f} ["
    assert any(line.startswith("| OMP-DDE | All tasks | 6 | 2/2 | 0,1,2 | " + expected_iqm)
               for line in md.output.splitlines())
    assert "| DP3 | All tasks | 1 | 1/2 | 0 |" in md.output
    assert f"| OMP-DDE | MP1 | {p_improvement_by_hand(X, Y):.2f} [" in md.output
    assert "| Method | NFE |" in md.output  # the paper-style table comes first
    assert "Still training" in md.output  # the synthetic runs have no status.json saying done

    latex = runner.invoke(app, base + ["--format", "latex"])
    assert latex.exit_code == 0, latex.output
    assert latex.output.count("\\begin{tabular}") == 3 and latex.output.count("\\end{tabular}") == 3
    assert "`" not in latex.output and "\\texttt{last}" in latex.output
    assert "P(X $>$ Y)" in latex.output

    out = runner.invoke(app, base + ["--format", "csv"])
    assert out.exit_code == 0, out.output
    rows = list(csv.DictReader(io.StringIO(out.output)))
    iqm = next(r for r in rows if r["kind"] == "aggregate" and r["method"] == "OMP-DDE"
               and r["group"] == stats.SUITE and r["metric"] == "IQM")
    assert float(iqm["value"]) == pytest.approx(iqm_by_hand(X), abs=1e-4)
    assert float(iqm["low"]) <= float(iqm["value"]) <= float(iqm["high"])
    assert {(r["method"], r["other"]) for r in rows if r["kind"] == "improvement"} >= {("OMP-DDE", "MP1"),
                                                                                       ("MP1", "OMP-DDE")}


def test_stats_section_says_how_the_numbers_were_obtained_as_the_tables_do(results):
    """Seed protocol, episodes, device, versions and float32 precision: the tables' own sentence (one function),
    in the --stats caption in Markdown and LaTeX and as a column of every CSV row."""
    from omp_bench.report.render import latex_escape

    for run in (results / "exp").glob("*/*/seed*"):
        (run / "environment.json").write_text(json.dumps({
            "device_name": "NVIDIA H100", "versions": {"torch": "2.13.0", "mujoco": "3.3.0", "metaworld": "3.1.1",
                                                       "gymnasium-robotics": "1.4.0"},
            "precision": {"matmul": "ieee", "conv": "tf32"}}))
    runs = tables.collect(results, "exp", "last")
    line = tables.provenance_line(runs)
    assert line.startswith("Evaluation seeds: the same seeds at every evaluation (eval.fresh_seeds false).")
    assert "Episodes: 10 per evaluation, 10 behind each run's score." in line
    assert "Meta-World v3 on MuJoCo 3.3; the published numbers: v2 on mujoco-py." in line
    assert "Stack: NVIDIA H100; torch 2.13.0, mujoco 3.3.0" in line and "float32 matmul ieee, conv tf32" in line
    assert line in tables.make_table(results, "main", "markdown", False, "last", "exp")
    assert line in tables.per_task_table(results, "last", "exp")
    md = stats.report(runs, "markdown", "last", 100, 0)
    assert md.split("| X | Y |")[0].count(line) == 1  # in the aggregates' caption
    assert latex_escape(line) in stats.report(runs, "latex", "last", 100, 0)
    rows = list(csv.DictReader(io.StringIO(stats.report(runs, "csv", "last", 100, 0))))
    assert rows and {r["provenance"] for r in rows} == {line}
    cli = CliRunner().invoke(app, ["table", "--results", str(results), "--experiment", "exp", "--score", "last",
                                   "--stats", "--reps", "100"])
    assert cli.exit_code == 0 and cli.output.split("| Method | Group |")[1].count(line) == 1, cli.output


def test_table_stats_refuses_bad_options(results):
    runner = CliRunner()
    r = runner.invoke(app, ["table", "--results", str(results), "--stats", "--reps", "10"])
    assert r.exit_code != 0 and "--reps must be at least 100" in str(r.exception)
    r = runner.invoke(app, ["table", "--results", str(results), "--stats", "--memory"])
    assert "--stats goes with the method tables" in str(r.exception)


def test_single_seed_cells_say_n1_with_a_wilson_interval(results):
    text = tables.per_task_table(results, "last", "exp")
    reach = next(line for line in text.splitlines() if line.startswith("| metaworld-reach |"))
    low, high = stats.wilson_interval(6, 10)
    assert f"60.0 [{100 * low:.0f}, {100 * high:.0f}] (n=1, 10 ep.)" in reach  # DP3's one seed
    assert "(n=3)" in reach and "± 0.0" not in text
    rows, cols = tables.build_rows("main", [r for r in tables.collect(results, "exp", "last") if r.method == "dp3"],
                                   with_paper=False)
    assert "60.0 (n=1)" in tables.render(rows, cols, "markdown", False, "cap")


def test_single_seed_top5_interval_pools_the_episodes_of_the_five_best_evaluations(tmp_path):
    """One seed, seven evaluations of 10 episodes: top5 averages 0.9, 0.7, 0.6, 0.5, 0.2 (58.0%) and its Wilson
    interval is over those 50 episodes, 29 successes: [44.2, 70.6] by the closed form. The five worst would give
    14 of 50, [17, 42]."""
    make_run(tmp_path, "dp3", "metaworld-reach", 0, [0.0, 0.2, 0.9, 0.5, 0.7, 0.1, 0.6])
    reach = next(line for line in tables.per_task_table(tmp_path, "top5", "exp").splitlines()
                 if line.startswith("| metaworld-reach |"))
    assert "58.0 [44, 71] (n=1, 50 ep.)" in reach, reach


# -- every table in every format --------------------------------------------------------------------------------
def memory_json(tmp_path):
    path = tmp_path / "memory.json"
    path.write_text(json.dumps({"header": {"device": "cpu", "batch": 16}, "rows": [
        {"task": "adroit-hammer", "points": 512, "horizon": 4, "method": "omp-jvp (forward JVP)",
         "peak_allocated_mb": None, "peak_rss_above_baseline_mb": 900.0, "saved_for_backward_mb": 300.0,
         "step_seconds": 1.5}]}))
    return path


def all_tables(results, tmp_path, fmt):
    return {"main": tables.make_table(results, "main", fmt, True, "last", "exp"),
            "per-task": tables.per_task_table(results, "last", "exp", fmt),
            "memory": tables.memory_table(memory_json(tmp_path), fmt),
            "stats": stats.report(tables.collect(results, "exp", "last"), fmt, "last", 100, 0)}


def test_every_table_in_latex_is_a_booktabs_table_without_markdown(results, tmp_path):
    for name, text in all_tables(results, tmp_path, "latex").items():
        assert text.count("\\begin{tabular}") == text.count("\\end{tabular}") >= 1, name
        assert "\\toprule" in text and "\\bottomrule" in text, name
        assert "`" not in text and "**" not in text and "| " not in text, name  # no Markdown left
        assert latex_problems(text) == [], name  # specials escaped, rows as wide as their tabular, ...
    memory = all_tables(results, tmp_path, "latex")["memory"]
    assert "\\texttt{peak\\_rss\\_above\\_baseline\\_mb}" in memory and "omp-jvp (forward JVP) & 900" in memory


def test_every_table_in_csv_parses_with_one_width(results, tmp_path):
    for name, text in all_tables(results, tmp_path, "csv").items():
        rows = list(csv.reader(io.StringIO(text)))
        assert len(rows) >= 2 and len({len(r) for r in rows}) == 1, name
        assert not any(cell.startswith("|") for r in rows for cell in r), name


# -- the LaTeX tables compile: checked with a LaTeX parser (pylatexenc), since CI has no TeX ------------------------
# What the tables may use: LaTeX 2e, booktabs and multirow (the packages a paper loads for them). Any other macro
# would be pdflatex's "Undefined control sequence".
LATEX_MACROS = {"centering", "scriptsize", "caption", "noindent", "textbf", "texttt", "toprule", "midrule",
                "bottomrule", "multirow", "multicolumn", "pm", "\\", "%", "_", "#", "&", "$", "{", "}"}
LATEX_ENVIRONMENTS = {"table", "table*", "tabular"}
MACRO_GROUPS = {"multirow": 3, "multicolumn": 3, "caption": 1, "textbf": 1, "texttt": 1}  # arguments it takes


def latex_problems(doc: str) -> list[str]:
    """What pdflatex would refuse in tables (a document's body): unbalanced braces, environments or math (the parser's
    own errors), an undefined macro or environment, a macro without its arguments, a comment (an unescaped %), a
    math-only character (_ ^ #) outside math, & outside a tabular, and a tabular row with more or fewer cells than
    its column spec."""
    from pylatexenc import latexwalker as lw

    try:
        nodes = lw.LatexWalker(doc, tolerant_parsing=False).get_latex_nodes()[0]
    except lw.LatexWalkerError as exc:
        return [str(exc).splitlines()[0]]
    problems: list[str] = []

    def groups_after(siblings, i):  # the {...} groups right after a macro the parser does not know the arguments of
        following = siblings[i + 1:]
        return next((k for k, n in enumerate(following) if not isinstance(n, lw.LatexGroupNode)), len(following))

    def walk(siblings, in_math=False, in_tabular=False):
        for i, n in enumerate(siblings):
            if isinstance(n, lw.LatexMacroNode):
                if n.macroname not in LATEX_MACROS:
                    problems.append(f"undefined control sequence \\{n.macroname}")
                parsed = sum(a is not None for a in (n.nodeargd.argnlist if n.nodeargd else []))
                if parsed + groups_after(siblings, i) < MACRO_GROUPS.get(n.macroname, 0):
                    problems.append(f"\\{n.macroname} without its {MACRO_GROUPS[n.macroname]} arguments")
                for a in (n.nodeargd.argnlist if n.nodeargd else []):
                    if a is not None:
                        walk([a], in_math, in_tabular)
            elif isinstance(n, lw.LatexEnvironmentNode):
                if n.environmentname not in LATEX_ENVIRONMENTS:
                    problems.append(f"undefined environment {n.environmentname}")
                if n.environmentname == "tabular":
                    check_rows(n)
                walk(n.nodelist, in_math, n.environmentname == "tabular")
            elif isinstance(n, lw.LatexCommentNode):
                problems.append(f"an unescaped % starts a comment: %{n.comment[:30]}")
            elif isinstance(n, lw.LatexMathNode):
                walk(n.nodelist, True, in_tabular)
            elif isinstance(n, lw.LatexGroupNode):
                walk(n.nodelist, in_math, in_tabular)
            elif isinstance(n, lw.LatexSpecialsNode) and n.specials_chars == "&" and not in_tabular:
                problems.append("& outside a tabular")
            elif isinstance(n, lw.LatexCharsNode) and not in_math and re.search(r"[_^#]", n.chars):
                problems.append(f"math-only character outside math in {n.chars.strip()[:40]!r}")

    def check_rows(env):
        spec = re.sub(r"@\{[^}]*\}|\|", "", env.nodeargd.argnlist[-1].latex_verbatim()[1:-1])
        columns = len(re.findall(r"[lcr]|p\{[^}]*\}", spec))
        cells, row, rows = 1, [], []
        body = env.nodelist
        for i, n in enumerate(body):
            if isinstance(n, lw.LatexMacroNode) and n.macroname == "\\":
                rows.append((cells, "".join(x.latex_verbatim() for x in row)))
                cells, row = 1, []
                continue
            row.append(n)
            if isinstance(n, lw.LatexSpecialsNode) and n.specials_chars == "&":
                cells += 1
            elif isinstance(n, lw.LatexMacroNode) and n.macroname == "multicolumn":
                span = body[i + 1].latex_verbatim()[1:-1] if i + 1 < len(body) else "1"
                cells += int(span) - 1 if span.isdigit() else 0
        for cells, text in rows:
            if cells != columns:
                problems.append(f"a row of {cells} cells in a tabular of {columns} columns: {text.strip()[:60]!r}")
        rest = "".join(x.latex_verbatim() for x in row)
        if re.sub(r"\\(bottomrule|midrule)|\s", "", rest):
            problems.append(f"a last row without \\\\: {rest.strip()[:60]!r}")

    walk(nodes)
    return problems


def latex_document(body: str) -> str:
    return ("\\documentclass{article}\\usepackage[utf8]{inputenc}\\usepackage{booktabs}\\usepackage{multirow}"
            "\\begin{document}\n" + body + "\n\\end{document}\n")


def test_every_latex_table_compiles(results, tmp_path):
    """Checked with the parser everywhere; also compiled with pdflatex where TeX is installed (CI has none)."""
    import shutil
    import subprocess

    body = "\n".join(all_tables(results, tmp_path, "latex").values())
    assert latex_problems(body) == []
    if shutil.which("pdflatex"):
        (tmp_path / "t.tex").write_text(latex_document(body))
        res = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "t.tex"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stdout[-3000:]


@pytest.mark.parametrize("broken, problem", [
    ("a & b & c \\\\", "a row of 3 cells in a tabular of 2 columns"),  # pdflatex: Extra alignment tab
    ("\\multicolumn{2}{c}{x} & y \\\\", "a row of 3 cells"),
    ("a & \\textsc{b} \\\\", "undefined control sequence \\textsc"),
    ("a_1 & b \\\\", "math-only character outside math"),
    ("10% & b \\\\", "an unescaped % starts a comment"),
    ("{a & b \\\\", "Unexpected closing environment: 'tabular'"),  # an unclosed brace
    ("a & b", "a last row without \\\\"),
    ("a & \\multirow{2}{*} \\\\", "\\multirow without its 3 arguments"),
])
def test_the_latex_check_finds_what_pdflatex_refuses(broken, problem):
    table = ("\\begin{table}[ht]\n\\begin{tabular}{@{}lc@{}}\n\\toprule\nx & y \\\\\n\\midrule\n" + broken
             + "\n\\bottomrule\n\\end{tabular}\n\\caption{c}\n\\end{table}")
    assert any(problem in p for p in latex_problems(table)), latex_problems(table)
    assert latex_problems(table.replace(broken, "a & b \\\\")) == []  # the same table mended passes
