"""`omp-bench bench demo-job`: make demo's job here against a baseline checkout, interleaved."""
import re
import sys
from pathlib import Path

import pytest

from omp_bench.bench import demo_job, interleaved
from omp_bench.core.errors import UserError

ROOT = Path(__file__).resolve().parents[2]


def test_the_job_timed_is_the_one_make_demo_runs():
    makefile = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^demo: install\n((?:\t.*\n)+)", makefile, re.M).group(1)
    first = recipe.replace("\\\n", " ").splitlines()[0].split()
    assert first[0] == "$(BIN)/omp-bench" and first[1:] == demo_job.DEMO_JOB


def test_a_baseline_without_its_venv_is_refused_naming_what_to_do(tmp_path):
    with pytest.raises(UserError, match=r"no \.venv/bin/omp-bench there; run `make install`"):
        demo_job.baseline_command(tmp_path)


def test_a_command_made_per_round_runs_with_each_rounds_own_arguments(tmp_path):
    write = "import sys; open(sys.argv[1], 'w').write('x')"
    commands = {name: (lambda r, n=name: [sys.executable, "-c", write, str(tmp_path / f"{n}-{r}")])
                for name in ("a", "b")}
    times = interleaved.time_commands(commands, rounds=2, warmup=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a--1", "a-0", "a-1", "b--1", "b-0", "b-1"]
    assert all(len(times[clock][n]) == 2 for clock in ("wall", "cpu") for n in "ab")


def test_this_checkouts_success_is_judged_against_the_baselines_interval_of_its_round():
    def evaluation(success):
        return {"success_rate": success, "episodes": 20}

    per_round = [{"baseline_s": 300.0, "this_s": 180.0, "baseline": evaluation(0.65), "this": evaluation(0.70)},
                 {"baseline_s": 280.0, "this_s": 170.0, "baseline": evaluation(0.65), "this": evaluation(0.10)}]
    rows = demo_job.round_rows(per_round)
    assert [r["inside"] for r in rows] == ["yes", "NO"]
    assert rows[0]["baseline_success"] == "65% [43%, 82%]" and rows[0]["ratio"] == "0.600"  # 13 of 20


def test_each_checkout_runs_its_own_omp_bench_into_its_own_folder(tmp_path):
    """The baseline's rounds run the baseline's executable: a command list built with a lambda per checkout in one
    comprehension ran the last checkout's executable for both (so 8ecfb03 timed this checkout against itself)."""
    commands = {"baseline X": ["/baseline/.venv/bin/omp-bench"], demo_job.THIS: ["/this/python", "-m", "omp_bench.cli"]}
    per_round = demo_job.round_commands(commands, lambda name, r: tmp_path / f"{name}-{r}")
    for name, argv in commands.items():
        for r in (0, 2):
            got = per_round[name](r)
            assert got[:len(argv)] == argv and got[len(argv):-2] == demo_job.DEMO_JOB
            assert got[-2:] == ["--results", str(tmp_path / f"{name}-{r}")]


def test_commands_start_in_the_folder_given_not_this_checkout(tmp_path):
    """bench demo-job starts both checkouts in an empty folder: a `python -m` child started in this checkout
    would import this checkout's omp_bench, whichever venv it belongs to (the baseline's run workers are such
    children), and so time this code twice."""
    check = f"import os, sys; sys.exit(os.getcwd() != {str(tmp_path)!r})"
    times = interleaved.time_commands({"a": [sys.executable, "-c", check]}, rounds=1, warmup=0, cwd=tmp_path)
    assert len(times["wall"]["a"]) == 1
    with pytest.raises(RuntimeError, match="exit status 1"):
        interleaved.time_commands({"a": [sys.executable, "-c", check]}, rounds=1, warmup=0)
