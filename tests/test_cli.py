"""Command names: the performance tools live under `bench`, re-evaluation is `reeval`; the old names still work."""
import re

import pytest
from typer.testing import CliRunner

from omp_bench.cli import app


@pytest.mark.parametrize("new, old", [(["bench", "memory"], ["profile-memory"]),
                                      (["bench", "latency"], ["profile-latency"]),
                                      (["bench", "train-step"], ["profile-train-step"]),
                                      (["bench", "derivatives"], ["profile-derivatives"]),
                                      (["reeval"], ["eval"])])
def test_renamed_commands_keep_their_old_names(new, old):
    runner = CliRunner()
    new_help, old_help = runner.invoke(app, [*new, "--help"]), runner.invoke(app, [*old, "--help"])
    assert new_help.exit_code == 0 and old_help.exit_code == 0, (new_help.output, old_help.output)
    options = set(re.findall(r"--[a-z][a-z-]+", new_help.output))
    assert len(options) > 1 and options == set(re.findall(r"--[a-z][a-z-]+", old_help.output))  # one command


def test_top_level_help_lists_bench_not_the_old_names():
    out = CliRunner().invoke(app, ["--help"]).output
    assert "bench" in out and "reeval" in out and "profile-memory" not in out
