"""The run folder's on-disk contract (omp_bench/core/rundir.py): paths, config.yaml, status.json, the ledger."""
import subprocess
import sys
from pathlib import Path

import pytest

from omp_bench.core import rundir
from omp_bench.core.errors import UserError


@pytest.mark.parametrize("key", [rundir.RunKey("omp-dde", "", "metaworld-reach", 0),
                                 rundir.RunKey("mp1", "-L_DA", "adroit-pen", 20)])
def test_run_path_builds_and_parses_back(tmp_path, key):
    path = key.path(tmp_path / "exp")
    assert path.name == f"seed{key.seed}"
    assert rundir.RunKey.parse(path.relative_to(tmp_path / "exp")) == key


@pytest.mark.parametrize("rel", ["omp-dde/metaworld-reach", "omp-dde/metaworld-reach/seedx", "a/b/c/d/seed0",
                                 "omp-dde/metaworld-reach/0"])
def test_other_paths_are_not_runs(rel):
    assert rundir.RunKey.parse(rel) is None


def test_config_is_claimed_once_and_a_different_one_refused(tmp_path):
    run_dir = tmp_path / "run"
    rundir.claim(run_dir, "abc123", {"method": "mp1"})
    assert rundir.config_hash_of(run_dir) == "abc123"  # read from the first line
    assert rundir.read_config_dict(run_dir) == {"method": "mp1"}
    rundir.claim(run_dir, "abc123", {"method": "mp1"})  # the same config: fine
    with pytest.raises(UserError, match="holds a different config"):
        rundir.claim(run_dir, "def456", {"method": "dp3"})
    assert rundir.config_hash_of(run_dir) == "abc123"  # nothing already written is lost


def test_a_folder_written_before_a_rename_stays_readable(tmp_path):
    """objective.adaptive_gamma (before issue 11) is read as adaptive_p, with its value, so table and reeval
    still load old runs; the stored file itself is not rewritten."""
    from omp_bench.core.config import resolve

    cfg = resolve("mp1", "metaworld-reach", 0, "smoke").to_dict()
    p = cfg["objective"].pop("adaptive_p")
    cfg["objective"]["adaptive_gamma"] = p
    run_dir = tmp_path / "old"
    rundir.claim(run_dir, "0ld", cfg)
    assert rundir.read_config(run_dir).objective["adaptive_p"] == p
    assert "adaptive_gamma" in rundir.config_file(run_dir).read_text()


def test_a_folder_written_before_drop_last_reads_back_as_what_it_was(tmp_path):
    """A config.yaml from before train.drop_last (no such key) was trained dropping every epoch's partial last
    batch: it reads back as drop_last true, not today's default, with the hash it recorded, so its worker claims
    and resumes the folder; today's `paper` (keeping the batch) is another run, refused there."""
    import yaml

    from omp_bench.core.config import resolve

    old = resolve("omp-dde", "metaworld-reach", 0, "paper").to_dict()
    del old["train"]["drop_last"]
    del old["objective"]["dde_precision"]  # older than that setting too
    del old["train"]["kept_precision"], old["train"]["keep_resume_state"]  # and than what a run keeps
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    rundir.config_file(run_dir).write_text(yaml.safe_dump({"config_hash": "ecf33a93b5f47f48", "config": old}))
    cfg = rundir.read_config(run_dir)
    assert cfg.train.drop_last is True
    # it kept float32 policies and its whole latest.pt, and goes on so when resumed (run/keep.py)
    assert cfg.train.kept_precision == "float32" and cfg.train.keep_resume_state is True
    assert cfg.config_hash() == rundir.config_hash_of(run_dir) == "ecf33a93b5f47f48"  # paper's pinned hash before
    rundir.claim(run_dir, cfg.config_hash(), cfg.to_dict())  # what the worker does before it resumes: no conflict
    assert "drop_last" not in rundir.config_file(run_dir).read_text()  # the stored file is not rewritten
    today = resolve("omp-dde", "metaworld-reach", 0, "paper")
    assert today.train.drop_last is False
    with pytest.raises(UserError, match="holds a different config"):
        rundir.claim(run_dir, today.config_hash(), today.to_dict())
    before = {"train": {"drop_last": True}, "objective": {"dde_precision": "inherit"}}
    assert resolve("omp-dde", "metaworld-reach", 0, "paper", before).config_hash() == \
        "ecf33a93b5f47f48"  # the old behaviour, asked for by name, is the old run


def test_a_folder_written_before_dde_precision_reads_back_as_what_it_was(tmp_path):
    """An OMP-DDE config.yaml from before objective.dde_precision ran its difference passes at the step's precision:
    it reads back as inherit with the hash it recorded; today's default (IEEE float32 passes) is another run. The key
    is filled only where the objective has it (MeanFlow's family), and a JVP's hash ignores it."""
    import yaml

    from omp_bench.core.config import resolve

    for method, hash_before in (("omp-dde", "bb088257dbb3522c"), ("omp-jvp", "ba7f1ec5c69f8988"), ("dp3", None)):
        old = resolve(method, "metaworld-reach", 0, "paper").to_dict()
        old["objective"].pop("dde_precision", None)
        run_dir = tmp_path / method
        run_dir.mkdir()
        rundir.config_file(run_dir).write_text(yaml.safe_dump({"config_hash": "recorded", "config": old}))
        cfg = rundir.read_config(run_dir)  # dp3's objective would refuse an unknown key here
        if hash_before is None:
            assert "dde_precision" not in cfg.objective
            continue
        assert cfg.objective["dde_precision"] == "inherit"
        assert cfg.config_hash() == hash_before  # the pinned hash before the setting
    today = resolve("omp-dde", "metaworld-reach", 0, "paper")
    assert today.objective["dde_precision"] == "fp32" and today.config_hash() != "bb088257dbb3522c"
    assert resolve("omp-jvp", "metaworld-reach", 0, "paper").config_hash() == "ba7f1ec5c69f8988"


def test_a_folder_without_config_is_refused(tmp_path):
    with pytest.raises(UserError, match="not a run folder"):
        rundir.read_config(tmp_path)


def test_status_updates_fields_and_survives_a_torn_file(tmp_path):
    rundir.write_status(tmp_path, state="running", epoch=1)
    rundir.write_status(tmp_path, epoch=2)
    assert rundir.read_status(tmp_path) == {"state": "running", "epoch": 2}
    rundir.status_file(tmp_path).write_text('{"state": "runn')  # a reader never sees this, but a copy might
    assert rundir.read_status(tmp_path) == {}


def test_find_runs_lists_only_run_folders(tmp_path):
    exp = tmp_path / "exp"
    keys = [rundir.RunKey("dp3", "", "adroit-door", 10), rundir.RunKey("omp-jvp", "full", "metaworld-reach", 0)]
    for k in keys:
        rundir.write_config(k.path(exp), "h", {})
    rundir.write_config(exp / "scratch" / "seed0", "h", {})  # too shallow to be a run
    assert [k for k, _ in rundir.find_runs(exp)] == sorted(keys, key=lambda k: k.rel)


def test_ledger_keeps_earlier_invocations(tmp_path):
    rundir.add_to_ledger(tmp_path, {"a/t/seed0": {"epochs": 1}}, {"methods": ["a"]})
    rundir.add_to_ledger(tmp_path, {"b/t/seed0": {"epochs": 2}}, {"methods": ["b"]})
    ledger = rundir.read_ledger(tmp_path)
    assert set(ledger["runs"]) == {"a/t/seed0", "b/t/seed0"} and len(ledger["invocations"]) == 2


def test_lock_is_exclusive_across_processes(tmp_path):
    lock = rundir.try_lock(tmp_path)
    assert lock is not None
    probe = ("import sys; from omp_bench.core import rundir; "
             "sys.exit(0 if rundir.try_lock(sys.argv[1]) is None else 1)")
    assert subprocess.run([sys.executable, "-c", probe, str(tmp_path)]).returncode == 0
    lock.close()
    assert subprocess.run([sys.executable, "-c", probe, str(tmp_path)]).returncode == 1


def test_reading_results_imports_no_torch(tmp_path):
    """report/ and `omp-bench status` read run folders through rundir, which must not pull in the training stack."""
    code = ("import sys; from omp_bench.core import rundir; from omp_bench.report import tables, scoring; "
            "from omp_bench.sweep import progress; sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2]).returncode == 0
