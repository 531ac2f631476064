"""The statistics' figures and speed-success from synthetic results folders: files written, legends right."""
import json

import imageio.v3 as iio
import pytest

from omp_bench.report import figures, stats_plots, tables
from test_stats import results  # noqa: F401 (the fixture: OMP-DDE and MP1 on two tasks x 3 seeds, one DP3 run)


@pytest.mark.parametrize("kind", sorted(stats_plots.KINDS))
def test_statistics_figures_are_written_as_png_and_pdf(results, tmp_path, kind):
    paths = stats_plots.KINDS[kind](results, tmp_path / "fig", "exp", "last", 200, 0)
    assert [p.suffix for p in paths] == [".png", ".pdf"]
    image = iio.imread(paths[0])
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 300
    assert paths[1].read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize("kind", sorted(stats_plots.KINDS))
def test_statistics_figures_say_how_their_runs_were_obtained(results, tmp_path, kind, monkeypatch):
    """The footnote carries the tables' provenance sentences (seed protocol, episodes) after the statistics'."""
    from omp_bench.report import tables

    seen = {}
    monkeypatch.setattr(stats_plots, "save_figure", lambda fig, stem: seen.update(fig=fig) or [stem])
    stats_plots.KINDS[kind](results, tmp_path / "fig", "exp", "last", 200, 0)
    notes = [t.get_text() for t in seen["fig"].texts if "bootstrap" in t.get_text()]
    assert len(notes) == 1
    line = tables.provenance_line(tables.collect(results, "exp", "last"))
    assert line and notes[0].endswith(line) and "Episodes:" in line


def test_speed_success_has_one_legend_entry_per_method_and_notes_short_top5(results, tmp_path, monkeypatch):
    latency = tmp_path / "latency.json"
    latency.write_text(json.dumps({"header": {"device": "cpu"}, "rows": [
        {"method": "omp-dde", "chunk_hz": 100.0}, {"method": "omp-dde", "runtime": "onnxruntime", "chunk_hz": 300.0},
        {"method": "mp1", "chunk_hz": 101.0}]}))
    seen = {}
    monkeypatch.setattr(figures, "save_figure", lambda fig, stem: seen.update(fig=fig) or [stem])
    figures.speed_success(results, latency, tmp_path, "exp", "top5")
    ax = seen["fig"].axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert len(labels) == 2 and labels[0].startswith("MP1 (NFE 1") and labels[1].startswith("OMP-DDE (NFE 1")
    assert "n=3" in labels[0]
    # bench latency --onnx's onnxruntime rows stay out: a method's point is at torch's rate
    assert sorted(float(c.lines[0].get_xdata()[0]) for c in ax.containers) == [100.0, 101.0]
    assert "fewer than 5 evaluations" in ax.get_title()  # two evaluations each: top5 averages epoch 0 in
    line = tables.provenance_line(tables.collect(results, "exp", "top5"))
    assert [t.get_text() for t in seen["fig"].texts if t.get_text().endswith(line)]  # the tables' own sentences


def test_training_curves_name_each_method_with_its_seeds(results, tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(figures, "save_figure", lambda fig, stem: seen.update(fig=fig) or [stem])
    figures.training_curves(results, tmp_path, "exp")
    labels = {t.get_text() for ax in seen["fig"].axes if ax.get_legend() for t in ax.get_legend().get_texts()}
    assert {"MP1 (3 seeds)", "OMP-DDE (3 seeds)", "DP3 (1 seeds)"} <= labels
    (note,) = [t.get_text() for t in seen["fig"].texts]
    assert note.endswith(tables.provenance_line(tables.collect(results, "exp"))) and "on MuJoCo 3." in note
