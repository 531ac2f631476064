"""Tables from synthetic results folders: aggregation order, missing seeds/tasks, the paper's flagged averages."""
import json

import pytest

from omp_bench.report import tables
from omp_bench.core.store import atomic_write_yaml


def make_run(root, method, task, seed, rates, variant=""):
    d = root / "exp" / method / variant / task / f"seed{seed}" if variant else root / "exp" / method / task / f"seed{seed}"
    d.mkdir(parents=True)
    from omp_bench.core.config import resolve

    cfg = resolve(method, task, seed, "smoke")
    atomic_write_yaml(d / "config.yaml", {"config_hash": cfg.config_hash(), "config": cfg.to_dict()})
    with open(d / "eval.jsonl", "w") as f:
        for i, r in enumerate(rates):
            f.write(json.dumps({"epoch": i, "success_rate": r, "episodes": 20}) + "\n")
    return d


def test_aggregation_is_run_score_then_seeds_then_task_weighted(tmp_path):
    # two easy tasks; top-5 of [0, .2, .4, .6, .8, 1.0] = 0.6 and of [.5]*6 = 0.5
    make_run(tmp_path, "omp-dde", "metaworld-reach", 0, [0, .2, .4, .6, .8, 1.0])
    make_run(tmp_path, "omp-dde", "metaworld-reach", 10, [.5] * 6)
    make_run(tmp_path, "omp-dde", "metaworld-door-open", 0, [1.0] * 6)
    make_run(tmp_path, "omp-dde", "metaworld-door-open", 10, [1.0] * 6)
    make_run(tmp_path, "omp-dde", "adroit-door", 0, [.1] * 6)
    make_run(tmp_path, "omp-dde", "adroit-door", 10, [.3] * 6)
    runs = tables.collect(tmp_path / "", "exp")
    rows, cols = tables.build_rows("main", runs, with_paper=False)
    (row,) = rows
    easy = row.cells["mw_easy"]
    assert easy.mean == pytest.approx((55.0 + 100.0) / 2)  # reach: mean(60, 50) = 55
    assert easy.std == pytest.approx((5.0 + 0.0) / 2)  # mean of per-task stds over seeds
    assert (easy.tasks_present, easy.tasks_expected) == (2, 21)
    assert row.cells["door"].mean == pytest.approx(20.0) and row.cells["door"].std == pytest.approx(10.0)
    # Average is task-weighted over the tasks present: (55 + 100 + 20) / 3
    assert row.cells["average"].mean == pytest.approx(175.0 / 3)
    text = tables.render(rows, cols, "markdown", False, "cap")
    assert "(2/21 tasks)" in text  # never silently averaged over fewer


def test_missing_seed_is_marked(tmp_path):
    make_run(tmp_path, "mp1", "metaworld-reach", 0, [1.0])
    make_run(tmp_path, "mp1", "metaworld-reach", 10, [1.0])
    make_run(tmp_path, "mp1", "metaworld-door-open", 0, [1.0])
    rows, cols = tables.build_rows("main", tables.collect(tmp_path, "exp"), with_paper=False)
    assert rows[0].cells["mw_easy"].missing_seeds
    assert "†" in tables.render(rows, cols, "markdown", False, "cap")


def test_missing_task_leaves_the_cell_empty(tmp_path):
    make_run(tmp_path, "mp1", "metaworld-reach", 0, [1.0])
    rows, _ = tables.build_rows("main", tables.collect(tmp_path, "exp"), with_paper=False)
    assert rows[0].cells["hammer"].mean is None and rows[0].cells["mw_hard"].mean is None


def test_paper_layout_and_flagged_average(tmp_path):
    make_run(tmp_path, "omp-jvp", "metaworld-reach", 0, [1.0])
    rows, cols = tables.build_rows("main", tables.collect(tmp_path, "exp"), with_paper=True)
    assert [r.label for r in rows] == ["DP", "AdaFlow", "CP", "DP3", "Simple DP3", "FlowPolicy", "MP1",
                                       "OMP-JVP", "OMP-DDE"]
    assert [c.title for c in cols] == ["Hammer", "Door", "Pen", "Easy (21)", "Medium (4)", "Hard (4)",
                                       "Very Hard (5)"]
    flags = tables.flagged_averages(rows)
    assert any(f.startswith("OMP-JVP") and "82.3" in f and "82.7" in f for f in flags)
    assert not any(f.startswith("MP1") for f in flags)  # 78.9 recomputes to 78.9
    latex = tables.render(rows, cols, "latex", True, tables.caption_for("main", [], "top5", rows, True))
    assert "\\toprule" in latex and "\\multicolumn{3}{c}{Adroit}" in latex and "\\multicolumn{4}{c}{Meta-World}" in latex
    assert latex.index("DP3") < latex.index("MP1") < latex.index("OMP-JVP") < latex.index("OMP-DDE")


def test_ablation_variants_map_to_paper_rows(tmp_path):
    make_run(tmp_path, "omp-dde", "metaworld-reach", 0, [0.5], variant="no-da")
    rows, _ = tables.build_rows("ablation", tables.collect(tmp_path, "exp"), with_paper=True)
    row = next(r for r in rows if r.method == "omp-dde" and r.variant == "-L_DA")
    assert row.cells["mw_easy"].mean == 50.0 and row.cells["mw_easy"].paper_mean == 86.1


def test_epsilon_and_horizon_variants_map_to_paper_rows(tmp_path):
    make_run(tmp_path, "omp-dde", "metaworld-reach", 0, [0.25], variant="eps-0.001")
    make_run(tmp_path, "omp-jvp", "metaworld-reach", 0, [0.75], variant="medium")
    runs = tables.collect(tmp_path, "exp")
    rows, _ = tables.build_rows("epsilon", [r for r in runs if r.method == "omp-dde"], with_paper=True)
    row = next(r for r in rows if r.variant == "0.001")
    assert row.cells["mw_easy"].mean == 25.0 and row.cells["mw_easy"].paper_mean == 87.2
    assert [r.variant for r in rows][:2] == ["0.005", "0.01"]  # the paper's row order
    rows, _ = tables.build_rows("horizon", [r for r in runs if r.method == "omp-jvp"], with_paper=True)
    row = next(r for r in rows if r.method == "omp-jvp" and r.variant == "medium")
    assert row.cells["mw_easy"].mean == 75.0 and row.cells["mw_easy"].paper_mean == 86.3


def test_grid_table_renders_each_variant_and_names_each_cells_seed_protocol(tmp_path):
    make_run(tmp_path, "omp-dde", "metaworld-reach", 0, [.5] * 3, variant="lambda-0.5")
    fresh = make_run(tmp_path, "omp-jvp", "metaworld-reach", 0, [1.0] * 3, variant="lambda-2")
    make_run(tmp_path, "omp-dde", "metaworld-reach", 0, [.2] * 3, variant="no-da")  # another grid's run
    text = tables.grid_table(tmp_path, "lambda-da", experiment="exp")
    assert "| OMP-JVP lambda-2 |" in text and "| OMP-DDE lambda-0.5 |" in text and "no-da" not in text
    assert "Evaluation seeds: the same seeds at every evaluation" in text  # older logs: fixed seeds
    with open(fresh / "eval.jsonl", "w") as f:
        for epoch in range(3):
            f.write(json.dumps({"epoch": epoch, "success_rate": 1.0, "episodes": 20, "seed_protocol": "fresh"}) + "\n")
    text = tables.grid_table(tmp_path, "lambda-da", experiment="exp")
    lines = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith("| OMP")}
    assert "(fresh seeds)" in lines["| OMP-JVP lambda-2"] and "(fixed seeds)" not in lines["| OMP-JVP lambda-2"]
    assert "(fixed seeds)" in lines["| OMP-DDE lambda-0.5"]
    with pytest.raises(tables.UserError, match="no runs of grid 'dde-tangent'"):
        tables.grid_table(tmp_path, "dde-tangent", experiment="exp")


def test_per_task_table_names_the_seed_protocol_of_its_runs(tmp_path):
    run = make_run(tmp_path, "mp1", "metaworld-reach", 0, [1.0])
    assert "Evaluation seeds: the same seeds at every evaluation" in tables.per_task_table(tmp_path, experiment="exp")
    with open(run / "eval.jsonl", "w") as f:
        f.write(json.dumps({"epoch": 0, "success_rate": 1.0, "episodes": 20, "seed_protocol": "fresh"}) + "\n")
    assert "Evaluation seeds: fresh seeds at every evaluation" in tables.per_task_table(tmp_path, experiment="exp")


def test_every_caption_says_ours_is_meta_world_v3_and_the_published_numbers_v2(tmp_path):
    """The references ran Meta-World v2 on mujoco-py: the versions the runs recorded, else the installed ones."""
    import re

    alone = tables.make_table(tmp_path / "no-results", "main", "markdown", with_paper=True)
    assert re.search(r"Meta-World v3 on MuJoCo 3\.\d+; the published numbers: v2 on mujoco-py\.", alone), alone
    run = make_run(tmp_path, "mp1", "metaworld-reach", 0, [1.0])
    (run / "environment.json").write_text(json.dumps({"versions": {"metaworld": "3.0.0", "mujoco": "3.2.7"}}))
    said = "Meta-World v3 on MuJoCo 3.2; the published numbers: v2 on mujoco-py."
    assert said in tables.per_task_table(tmp_path, experiment="exp")
    assert said in tables.make_table(tmp_path, "main", "latex", experiment="exp").replace("\\", "")


def test_a_table_of_runs_that_recorded_their_nfe_imports_no_torch(tmp_path):
    """Reading results is plain files: with the NFE in status.json (train_run writes it), `table` needs no objective."""
    import subprocess
    import sys

    from omp_bench.core import rundir

    for seed in (0, 10):
        rundir.write_status(make_run(tmp_path, "omp-dde", "metaworld-reach", seed, [0.5] * 6), nfe=7)
    code = ("import sys; from omp_bench.report import tables; "
            f"out = tables.make_table({str(tmp_path)!r}, 'main', 'csv'); "
            "print(out.splitlines()[1].split(',')[2], 'torch' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.stdout.split() == ["7", "False"], res.stderr[-2000:]


def test_a_run_trained_without_evaluation_says_so_and_counts_in_no_mean(tmp_path):
    """eval.enabled false: no evaluation line, so no score; the cells say "not evaluated" where such runs alone
    fill them, and a mean over evaluated runs is theirs alone (never pulled down as if it were 0%)."""
    make_run(tmp_path, "mp1", "metaworld-reach", 0, [0.8])
    unevaluated = make_run(tmp_path, "mp1", "metaworld-reach", 10, [])
    make_run(tmp_path, "mp1", "adroit-door", 0, [])  # the Door column: not evaluated at all
    for d in (unevaluated, tmp_path / "exp" / "mp1" / "adroit-door" / "seed0"):
        text = (d / "config.yaml").read_text()
        (d / "config.yaml").write_text(text.replace("enabled: true", "enabled: false"))
    runs = tables.collect(tmp_path, "exp")
    assert sorted((r.task, r.seed, r.evaluated) for r in runs) == [
        ("adroit-door", 0, False), ("metaworld-reach", 0, True), ("metaworld-reach", 10, False)]
    rows, cols = tables.build_rows("main", runs, with_paper=False)
    (row,) = rows
    assert row.cells["mw_easy"].mean == pytest.approx(80.0) and row.cells["average"].mean == pytest.approx(80.0)
    assert row.cells["door"].mean is None and row.cells["door"].not_evaluated
    assert not row.cells["hammer"].not_evaluated  # no run at all: "-"
    caption = tables.caption_for("main", runs, "top5", rows, False)
    text = tables.render(rows, cols, "markdown", False, caption)
    assert "| not evaluated |" in text and "| - |" in text
    assert "2 runs were not evaluated (eval.enabled false: adroit-door, metaworld-reach)" in text
    head, body, _ = tables.per_task_cells(runs, "top5")
    cells = dict((r[0], r[1]) for r in body)
    assert cells["adroit-door"] == "not evaluated" and cells["metaworld-reach"].startswith("80.0 [")
