"""Where suites, profiles, grids and the paper's tables come from: the shipped folders, the user's own folders
($OMP_BENCH_SUITES) and files named by path (the packaging that ships them: test_wheel.py)."""
from pathlib import Path

import pytest

from omp_bench.core import config, resources
from omp_bench.core.errors import UserError
from omp_bench.report import tables
from omp_bench.sweep import suites
from omp_bench.sweep import sweeper as sweep

ROOT = Path(__file__).resolve().parents[2]


def test_the_checkout_folders_are_read_from_a_checkout():
    assert resources.checkout_root() == ROOT
    assert resources.suites_dir() == ROOT / "suites" and resources.paper_dir() == ROOT / "results" / "paper"
    assert {"paper", "smoke", "adroit"} <= set(resources.names("suite"))
    assert resources.names("profile") == config.available_profiles() and {"paper", "quick", "smoke"} <= set(
        resources.names("profile"))
    assert {"loss", "epsilon", "horizon"} <= set(resources.names("grid"))
    assert tables.read_paper_csv("main_results.csv")


def test_a_users_folder_adds_suites_profiles_and_grids_and_wins_over_the_shipped(cli, tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    (mine / "profiles").mkdir(parents=True)
    (mine / "ablations").mkdir()
    (mine / "reach-only.yaml").write_text("description: just reach\ntasks: [metaworld-reach]\n")
    (mine / "profiles" / "tiny.yaml").write_text("description: smoke, shorter\ntrain: {epochs: 1}\n")
    (mine / "profiles" / "smoke.yaml").write_text("train: {epochs: 7}\n")  # shadows the shipped smoke
    (mine / "ablations" / "lr.yaml").write_text("variants: {long: {train: {epochs: 5}}, short: {}}\n")
    monkeypatch.setenv(resources.USER_FOLDERS_ENV, str(mine))

    assert "reach-only" in suites.available_suites() and "paper" in suites.available_suites()
    assert suites.load_suite("reach-only").tasks == ["metaworld-reach"]
    assert {"tiny", "smoke", "paper"} <= set(config.available_profiles())
    assert config.resolve("omp-dde", "metaworld-reach", 0, "tiny").train.epochs == 1
    assert config.resolve("omp-dde", "metaworld-reach", 0, "smoke").train.epochs == 7
    assert sweep.load_grid("lr").variants["long"] == {"train": {"epochs": 5}}
    with pytest.raises(UserError, match=r"unknown profile 'tinyy'; allowed: clean, mp1-code, paper, quick, smoke, tiny"):
        config.load_profile("tinyy")

    out = cli("list", "profiles")
    assert out.returncode == 0 and "tiny" in out.stdout and "shipped" in out.stdout


def test_a_missing_user_folder_or_file_is_a_one_line_error(cli, tmp_path, monkeypatch):
    monkeypatch.setenv(resources.USER_FOLDERS_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(UserError, match="OMP_BENCH_SUITES names .*nowhere.*not a folder"):
        suites.available_suites()
    monkeypatch.delenv(resources.USER_FOLDERS_ENV)
    for kind in ("suite", "profile", "grid"):
        with pytest.raises(UserError, match=f"missing {kind} file: .*absent.yaml"):
            resources.find(kind, str(tmp_path / "absent.yaml"))
    out = cli("train", "--method", "omp-dde", "--task", "metaworld-reach", "--profile", str(tmp_path / "p.yml"))
    assert out.returncode == 2 and "missing profile file" in out.stderr + out.stdout and "Traceback" not in out.stderr


def test_a_profile_given_by_path_is_planned_from_its_current_content(tmp_path):
    """The plan memo keys a path profile on the file's own stamp: an edited file is never served stale."""
    profile = tmp_path / "mine.yaml"
    profile.write_text("train: {epochs: 3}\n")
    spec = sweep.SweepSpec(methods=["omp-dde"], seeds=[0], tasks=["metaworld-reach"], profile=str(profile),
                           results=tmp_path / "runs")
    assert spec.experiment_name() == "tasks-mine"
    assert sweep.plan(spec)[0].cfg.train.epochs == 3
    profile.write_text("train: {epochs: 12}\n")
    assert sweep.plan(spec)[0].cfg.train.epochs == 12


def test_an_install_without_its_package_data_says_so(tmp_path, monkeypatch):
    """Not a checkout (no pyproject.toml beside the package) and no omp_bench/suites: a clear error, not an empty
    list of allowed names."""
    monkeypatch.setattr(resources, "_PACKAGE", tmp_path / "site-packages" / "omp_bench")
    assert resources.checkout_root() is None
    with pytest.raises(UserError, match="shipped suites folder is missing: .*omp_bench/suites .reinstall"):
        config.load_profile("smoke")
