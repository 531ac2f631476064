"""Bad input never crashes: each case runs the real CLI in a subprocess, in a fresh folder, and must exit with code
2, no traceback, a short message naming the bad value, and nothing written.

Every case is refused before any simulator or training work (most before torch is imported), so the file is fast.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from omp_bench.data.zarr_io import write_dataset

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 8  # click's usage errors take a few lines with their box; our own errors are one line

TRAIN = ["train", "--method", "omp-dde", "--task", "metaworld-reach", "--profile", "smoke"]
RUN = ["run", "--tasks", "metaworld-reach", "--methods", "mp1", "--profile", "smoke", "--dry-run"]
DEMOS = ["demos", "--task", "metaworld-reach", "--profile", "smoke"]
NOSIM = ["train", "--method", "omp-dde", "--profile", "smoke", "--no-eval"]  # a dataset without a simulator
NOSIM_RUN = ["run", "--methods", "mp1", "--profile", "smoke", "--no-eval", "--dry-run"]

CASES = [
    # train: typed, bounded settings (pydantic), checked at resolution
    (TRAIN + ["--set", "train.batch_size=0"], "train.batch_size=0: must be >= 1"),
    (TRAIN + ["--set", "train.lr=abc"], "train.lr='abc': must be a number"),
    (TRAIN + ["--set", "train.epochs=-1"], "train.epochs=-1: must be >= 1"),
    (TRAIN + ["--set", "horizon.horizon=2"], "horizon.horizon=2 must be >= n_obs_steps - 1 + n_action_steps"),
    (TRAIN + ["--set", "data.points_stored=0"], "data.points_stored=0: must be >= 1"),
    (TRAIN + ["--set", "train.train_points=4096"], "train.train_points=4096 must be <= data.points_stored"),
    (TRAIN + ["--set", "objective.epsilon=-0.5"], "objective.epsilon=-0.5: must be > 0"),
    (TRAIN + ["--set", "network.use_pc_color=maybe"], "network.use_pc_color='maybe': must be true or false"),
    (TRAIN + ["--set", "train.nope=1"], "unknown config key 'train.nope'"),
    (TRAIN + ["--set", "objective.lambda_daa=1"], "unknown OMP objective setting 'objective.lambda_daa'; allowed: "),
    (TRAIN + ["--set", "objective.adaptive_gamma=0.5"], "objective.adaptive_gamma was renamed objective.adaptive_p"),
    (TRAIN + ["--set", "train.epochs"], "malformed --set"),
    (TRAIN + ["--device", "gpu"], "train.device='gpu': allowed: auto, cpu, mps, cuda, cuda:N"),
    (TRAIN + ["--device", "cuda:99"], "'cuda:99'"),  # no machine has it: CUDA missing, or too few devices
    (TRAIN + ["--out", "afile/run"], "afile is a file"),
    (TRAIN + ["--dataset", "missing.zarr"], "missing dataset"),
    (TRAIN + ["--dataset", "nan.zarr"], "data/action has NaN or inf in 2 of 30 rows (first: 3, 17)"),
    (TRAIN + ["--dataset", "adir"], "corrupt dataset adir"),
    (TRAIN + ["--dataset", "pickle.zarr"], "corrupt dataset pickle.zarr: zarr cannot read data/action (ValueError: "
                                           "No Zarr data type found that matches"),
    (TRAIN + ["--dataset", "robot.zarr"], "dataset robot.zarr has 7-D data/action, but task metaworld-reach takes "
                                          "4-D actions"),
    (TRAIN + ["--dataset", "xyz.zarr", "--set", "network.use_pc_color=true"],
     "dataset xyz.zarr has xyz clouds (3 channels), but network.use_pc_color=true needs xyz+rgb (6)"),
    (["train", "--method", "nope", "--task", "metaworld-reach"], "unknown method 'nope'"),
    (["train", "--method", "nolab.flows:Flow", "--task", "metaworld-reach"],
     "method 'nolab.flows:Flow' (module path): cannot import module 'nolab.flows': no module named 'nolab'"),
    (["train", "--method", "mp1", "--task", "metaworld-nope"], "unknown task 'metaworld-nope'"),
    (["train", "--method", "mp1", "--task", "metaworld-reach", "--profile", "nope"], "unknown profile 'nope'"),
    (["train", "--method", "mp1", "--task", "metaworld-reach", "--seed", "x"], "'--seed'"),
    # a dataset without a simulator (docs/data.md)
    (["train", "--method", "omp-dde", "--profile", "smoke", "--dataset", "robot.zarr"], "give --task"),
    (NOSIM + ["--dataset", "robot.zarr", "--task", "a b"], "task label 'a b' of dataset robot.zarr is not a plain"),
    (NOSIM_RUN + ["--datasets", "xyz.zarr,missing.zarr"], "missing dataset: missing.zarr"),  # the rest: test_sweep
    (["data", "from-numpy", "ragged.npz", "--out", "new.zarr"], "bad arrays for a dataset: its arrays have "
                                                                 "different row counts"),  # the rest: test_convert
    (["data", "check", "nan.zarr"], "corrupt dataset nan.zarr: data/action has NaN or inf"),
    # run: every option at planning, so --dry-run reports it
    (RUN + ["--executor", "kube"], "unknown executor 'kube'; allowed: local, ray, slurm"),
    (RUN + ["--workers", "0"], "--workers must be at least 1, not 0"),
    (RUN + ["--seeds", "-1"], "seed -1: seeds must be >= 0"),
    (RUN + ["--seeds", "a,b"], "expected a comma-separated list of integers, got 'a,b'"),
    (RUN + ["--grid", "nope"], "unknown grid 'nope'"),
    (RUN + ["--grid", "bad-grid.yaml"], "grid 'bad-grid' variant 'b': objective.lambda_disp=-1: must be >= 0"),
    (RUN[:-3] + ["--profile", "bad-profile.yaml", "--dry-run"], "train.batch_size='8': must be an integer"),
    (RUN + ["--results", "afile"], "afile is a file"),
    (RUN + ["--set", "train.device=cuda:99"], "'cuda:99'"),
    (RUN + ["--set", "objective.flow_ratio=2"], "objective.flow_ratio=2: must be <= 1"),
    (RUN + ["--set", "data.dataset=nan.zarr"], "data/action has NaN or inf"),
    (RUN + ["--set", "data.dataset=robot.zarr"], "robot.zarr has 7-D data/action, but task metaworld-reach takes"),
    (RUN[:-1] + ["--no-wait"], "--no-wait applies to --executor slurm only"),
    (RUN + ["--gpus", "2"], "--gpus 2: a run trains on one GPU; allowed: 0 or 1"),  # it used one of the two
    (RUN + ["--set", "train.compile=true", "--set", "objective.jvp_mode=mp1"],
     "objective.jvp_mode=mp1 cannot run with train.compile=true"),
    (["run", "--suite", "nope", "--methods", "mp1", "--dry-run"], "unknown suite 'nope'"),
    (["run", "--tasks", "metaworld-reach", "--methods", "nope", "--dry-run"], "unknown method 'nope'"),
    # demos
    (DEMOS + ["--episodes", "0"], "data.demos=0: must be >= 1"),
    (DEMOS + ["--out", "afile"], "--out afile is a file"),
    # was overwritten after the episodes' roll-out (zarr's mode "w" empties a folder first)
    (DEMOS + ["--out", "nan.zarr"], "--out nan.zarr exists; give a new path (nothing was written)"),
    (DEMOS + ["--workers", "0"], "'--workers'"),
    (["demos", "--task", "metaworld-reach", "--suite", "paper"], "give exactly one of --task"),
    (["demos", "--task", "adroit-nope"], "unknown task 'adroit-nope'"),
    # reeval (and its old name, eval)
    (["reeval", "--run", "missing"], "not a run folder (no config.yaml): missing"),
    # export --onnx: a folder that is not a finished run
    (["export", "--onnx", "missing"], "no run folder missing"),
    (["export", "--onnx", "adir"], "run folder adir has no export/model.safetensors: a run exports its policy when "
                                   "training finishes"),
    (["export", "adir"], "omp-bench export writes one format: --onnx"),
    (["reeval", "--run", "missing", "--checkpoint", "middle"], "unknown checkpoint 'middle'"),
    (["eval", "--run", "missing", "--episodes", "0"], "'--episodes'"),
    (["reeval", "--run", "missing", "--workers", "0"], "--workers must be at least 1, not 0"),
    (["reeval", "--run", "missing", "--episodes", "2", "--video", "5"], "--video must be between 0 and --episodes"),
    # status
    (["status", "--results", "afile"], "results folder afile is a file; it must be a folder"),
    (["status", "--results", "nope"], "missing results folder: nope"),
    # table
    (["table", "--score", "top0"], "unknown score 'top0'"),
    (["table", "--format", "html"], "unknown format 'html'"),
    (["table", "--out", "adir"], "--out adir is a folder"),
    (["table", "--ablation", "--epsilon"], "choose at most one of"),
    (["table", "--results", "afile"], "results folder afile is a file"),
    (["table", "--results", "nope"], "missing results folder: nope"),  # without --paper there is nothing to show
    (["table", "--paper", "--results", "afile"], "results folder afile is a file"),
    (["table", "--paper", "--stats", "--results", "nope"], "missing results folder: nope"),  # stats need runs
    # plot
    (["plot", "bars"], "unknown plot 'bars'; allowed: curves, speed-success, velocity"),
    (["plot", "curves", "--out", "afile"], "--out afile is a file"),
    (["plot", "curves", "--results", "afile"], "results folder afile is a file"),
    # bench (and its old names, profile-*)
    (["bench", "latency", "--device", "cuda:99"], "'cuda:99'"),
    (["bench", "latency", "--calls", "0"], "'--calls'"),
    (["bench", "latency", "--methods", "nope"], "unknown method 'nope'"),
    (["bench", "memory", "--jvp-modes", "weird"], "unknown jvp mode 'weird'"),
    (["bench", "memory", "--out", "adir"], "--out adir is a folder"),
    (["bench", "memory", "--horizons", "4,x"], "got '4,x'"),
    (["bench", "train-step", "--profiles", "nope"], "unknown profile 'nope'"),
    (["bench", "demo-job", "--baseline", "nowhere"], "--baseline nowhere: no .venv/bin/omp-bench there"),
    (["bench", "dry-run", "--suite", "nope"], "unknown suite 'nope'"),
    (["bench", "dry-run", "--methods", "nope"], "unknown method 'nope'"),
    (["bench", "dde-precision", "--down-dims", "30"], "--down-dims '30': positive multiples of 8"),
    (["bench", "dde-precision", "--epsilons", "0.1"], "--epsilons '0.1': numbers in (0, 0.05]"),
    (["bench", "train-step", "--method", "nope"], "unknown method 'nope'"),
    (["bench", "eval-step", "--task", "metaworld-nope"], "unknown task 'metaworld-nope'"),
    (["bench", "eval-step", "--out", "adir"], "--out adir is a folder"),
    (["bench", "demos", "--task", "metaworld-nope"], "unknown task 'metaworld-nope'"),
    (["bench", "demos", "--profile", "nope"], "unknown profile 'nope'"),
    (["bench", "derivatives", "--rounds", "0"], "--rounds must be >= 1, got 0"),
    (["bench", "syncs", "--device", "cpu"], "--device 'cpu': allowed: meta (a stand-in for CUDA), cuda, cuda:N"),
    (["bench", "syncs", "--device", "cuda:99"], "'cuda:99'"),  # no machine has it: CUDA missing, or too few
    (["profile-latency", "--device", "gpu"], "unknown device 'gpu'"),
    (["profile-memory", "--out", "afile/memory.json"], "afile is a file"),
    # experts
    (["experts", "install", "--from", "afile"], "--from afile is not a folder"),
    (["experts", "report", "--episodes", "0"], "'--episodes'"),
    (["experts", "report", "--tasks", "metaworld-nope"], "unknown task 'metaworld-nope'"),
    (["experts", "report", "--doc", "adir"], "--doc adir is a folder"),
    # config
    (["config", "--method", "nope", "--task", "metaworld-reach"], "unknown method 'nope'"),
    (["config", "--method", "mp1", "--task", "metaworld-reach", "--set", "eval.episodes=ten"],
     "eval.episodes='ten': must be an integer"),
    (["config", "--method", "dp3", "--task", "metaworld-reach", "--set", "objective.inference_steps=0"],
     "objective.inference_steps=0: must be >= 1"),
    # show
    (["show", "--task", "metaworld-nope"], "unknown task 'metaworld-nope'"),
    (["show", "--task", "metaworld-reach", "--out", "pc.gif"], "unknown image format '.gif'"),
    (["show", "--task", "metaworld-reach", "--out", "adir"], "--out adir is a folder"),
    (["show", "--task", "metaworld-reach", "--points", "0"], "'--points'"),
]


def omp_bench(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               COLUMNS="200", MUJOCO_GL="egl")
    return subprocess.run([sys.executable, "-m", "omp_bench.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def snapshot(folder: Path) -> dict[str, float]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


@pytest.fixture
def workdir(tmp_path):
    return make_workdir(tmp_path)


def make_workdir(tmp_path: Path) -> Path:
    """A fresh folder holding a file and a folder, for the options that need the other kind."""
    (tmp_path / "afile").write_text("not a folder\n")
    (tmp_path / "adir").mkdir()
    (tmp_path / "bad-grid.yaml").write_text("variants:\n  a: {}\n  b: {objective: {lambda_disp: -1}}\n")
    (tmp_path / "bad-profile.yaml").write_text("train: {batch_size: '8'}\n")  # a string where a number belongs
    rng = np.random.default_rng(0)
    arrays = {"point_cloud": rng.normal(size=(30, 256, 6)), "state": rng.normal(size=(30, 9)),
              "action": rng.normal(size=(30, 4))}  # Meta-World's sizes
    arrays["action"][[3, 17]] = np.nan  # the dataset a broken converter writes: refused on open
    write_dataset(tmp_path / "nan.zarr", {k: v.astype(np.float32) for k, v in arrays.items()}, np.array([10, 30]))
    fine = {k: np.nan_to_num(v).astype(np.float32) for k, v in arrays.items()}
    write_dataset(tmp_path / "robot.zarr", {**fine, "action": np.zeros((30, 7), np.float32)}, np.array([30]))
    write_pickled_actions(tmp_path / "pickle.zarr", fine)
    write_dataset(tmp_path / "xyz.zarr", {**fine, "point_cloud": fine["point_cloud"][..., :3]}, np.array([30]))
    np.savez(tmp_path / "ragged.npz", **{**fine, "state": fine["state"][:29]}, episode_ends=np.array([30]))
    return tmp_path


def write_pickled_actions(path: Path, arrays: dict) -> None:
    """A zarr format 2 dataset whose data/action is an object array behind numcodecs' pickle codec (what zarr 2
    wrote for `dtype=object, object_codec=Pickle()`), which zarr 3 refuses to open. zarr 3 cannot write one, so
    its metadata and its one chunk are written here as zarr 2 did, the chunk by numcodecs itself."""
    import json

    import numcodecs

    write_dataset(path, {k: v for k, v in arrays.items() if k != "action"}, np.array([len(arrays["action"])]))
    codec = numcodecs.Pickle()
    rows = np.empty(len(arrays["action"]), dtype=object)
    rows[:] = [list(r) for r in arrays["action"]]
    folder = path / "data" / "action"
    folder.mkdir()
    (folder / ".zarray").write_text(json.dumps({
        "zarr_format": 2, "shape": [len(rows)], "chunks": [len(rows)], "dtype": "|O", "compressor": None,
        "fill_value": 0, "filters": [codec.get_config()], "order": "C", "dimension_separator": "."}))
    (folder / "0").write_bytes(codec.encode(rows))


def assert_refused(result: subprocess.CompletedProcess, needle: str, before: dict, after: dict) -> None:
    out = result.stdout + result.stderr
    assert result.returncode == 2, out
    assert "Traceback" not in out, out
    assert needle in " ".join(out.split()), out  # rich may wrap a long line
    lines = result.stderr.strip().splitlines()
    assert len(lines) <= MAX_LINES if "Usage:" in result.stderr else len(lines) == 1, out  # ours: one line
    assert after == before, f"written: {sorted(set(after) - set(before))}"


@pytest.fixture(scope="module")
def refused(request, run_ahead):
    """Each case's command, in a fresh folder of its own, run ahead two at a time: (result, before, after)."""
    def refuse(args: tuple, folder: Path):
        folder = make_workdir(folder)
        before = snapshot(folder)
        return omp_bench(list(args), folder), before, snapshot(folder)

    return run_ahead(request, "test_bad_input_is_a_short_error_with_exit_code_2_and_nothing_written", "args", refuse)


@pytest.mark.parametrize("args, needle", CASES, ids=[" ".join(a[:2] + a[-2:]) for a, _ in CASES])
def test_bad_input_is_a_short_error_with_exit_code_2_and_nothing_written(refused, args, needle):
    result, before, after = refused[tuple(args)].result()
    assert_refused(result, needle, before, after)


@pytest.mark.parametrize("fmt", ["markdown", "csv"])
def test_table_paper_without_results_prints_the_published_numbers_alone(workdir, fmt):
    """A fresh clone has no results folder: `table --paper` is not refused; it prints the paper's numbers and one
    line naming the folder it found no runs in (in the caption; CSV has none, so on stderr)."""
    before = snapshot(workdir)
    result = omp_bench(["table", "--paper", "--results", "nope", "--format", fmt], workdir)
    assert result.returncode == 0 and "Traceback" not in result.stdout + result.stderr, result.stderr
    note = "No runs of ours found (no results folder nope): the paper's published numbers alone."
    if fmt == "markdown":
        assert "| OMP-DDE | 1 | - [paper 100±0] |" in result.stdout and note in result.stdout
    else:
        rows = {r["method"]: r for r in __import__("csv").DictReader(__import__("io").StringIO(result.stdout))}
        assert rows["omp-dde"]["mw_easy_paper_mean"] == "89" and rows["omp-dde"]["mw_easy_mean"] == ""
        assert result.stderr.strip() == note
    assert snapshot(workdir) == before
