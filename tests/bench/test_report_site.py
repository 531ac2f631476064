"""The results site's benchmark (`omp-bench bench report`): its synthetic experiment is what the report reads as
a real one (scored runs with videos and top-k files), and a bad run count is one line."""
import pytest

from omp_bench.bench import report_site
from omp_bench.core import rundir
from omp_bench.core.errors import UserError
from omp_bench.report import tables


def test_the_synthetic_experiment_reads_as_scored_runs_with_videos_and_top_k(tmp_path):
    assert report_site.synthetic_experiment(tmp_path / "bench", 3) == 3
    runs = tables.collect(tmp_path, "bench")
    assert [(r.method, r.seed) for r in runs] == [("omp-dde", 0), ("omp-dde", 1), ("omp-jvp", 0)]
    for r in runs:
        assert r.evaluations == report_site.EVALUATIONS and r.score is not None and r.episodes == 100
        assert len(list((r.path / rundir.VIDEOS).glob("*.mp4"))) == report_site.VIDEOS
        assert len(rundir.top_checkpoints(r.path)) == 5 and rundir.read_status(r.path)["state"] == "done"
    with pytest.raises(UserError, match="--runs must be between 1 and"):
        report_site.synthetic_experiment(tmp_path / "other", 0)
