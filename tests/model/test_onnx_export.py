"""The ONNX sampler (model/onnx_export.py) equals the torch policy to 1e-4 for every method, and a trained run goes
through `omp-bench export --onnx` and examples/deploy.py on a real environment, on torch and on onnxruntime."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from omp_bench.core import config, rundir
from omp_bench.model import onnx_export

ROOT = Path(__file__).resolve().parents[2]
# one UNet forward each; DP3 with 2 DDIM steps stands for the multi-step sampler (its 10 cost 5x the export time)
METHODS = {"omp-jvp": None, "omp-dde": None, "mp1": None, "flowpolicy": None,
           "dp3": {"objective": {"inference_steps": 2}}}


def window(batch: int, points: int, seed: int) -> tuple[dict, torch.Tensor]:
    """A random observation window of metaworld-reach's sizes (6-channel clouds, as the environment gives) and
    noise."""
    gen = torch.Generator().manual_seed(seed)
    obs = {"point_cloud": torch.rand(batch, 2, points, 6, generator=gen),
           "agent_pos": torch.rand(batch, 2, 9, generator=gen)}
    return obs, torch.randn(batch, 4, 4, generator=gen)


@pytest.mark.parametrize("method", METHODS)
def test_the_onnx_sampler_equals_torch_to_1e4(method, trained_looking_policy):
    cfg, policy = trained_looking_policy(method, METHODS[method])
    sess = onnx_export.session(onnx_export.to_onnx(policy, cfg, window(2, 64, 0)[0]))
    for batch, points, seed in ((1, 64, 1), (3, 48, 2)):  # batch and points other than the traced ones
        obs, noise = window(batch, points, seed)
        assert onnx_export.max_error(policy, sess, obs, noise) <= onnx_export.TOLERANCE
        out = onnx_export.run_session(sess, obs, noise)
        assert out["action"].shape == (batch, policy.n_action_steps, 4)  # the executed steps of the chunk
        expected = policy.predict_action(obs, noise=noise)["action"].numpy()
        assert abs(out["action"] - expected).max() <= onnx_export.TOLERANCE
    _, other = trained_looking_policy(method, METHODS[method])
    with torch.no_grad():  # the check can fail: the same graph against a policy with other weights
        for p in other.parameters():
            p.mul_(1.1)
    assert onnx_export.max_error(other, sess, *window(2, 64, 3)) > onnx_export.TOLERANCE


def test_a_sampler_with_an_operator_onnx_lacks_is_refused_in_one_line(trained_looking_policy, monkeypatch, capfd):
    """A plugin method's sampler may use what ONNX has no operator for: one line naming the method and the op."""
    from omp_bench.core.errors import UserError

    cfg, policy = trained_looking_policy("flowpolicy")
    sample = policy.objective.sample
    monkeypatch.setattr(policy.objective, "sample", lambda net, noise, cond: torch.special.zeta(
        sample(net, noise, cond).abs() + 2.0, torch.tensor(2.0)))
    with pytest.raises(UserError, match=r"^method flowpolicy: its sampler does not export to ONNX \(opset 17\): "
                                        r"Exporting the operator 'aten::special_zeta' to ONNX opset version 17 is "
                                        r"not supported$"):
        onnx_export.to_onnx(policy, cfg, window(2, 32, 0)[0])
    assert "graph" not in capfd.readouterr().out  # the exporter's own dump of the graph stays out of the output

# a finished smoke run: one epoch, one 12-step evaluation episode
RUN_SETTINGS = {"env": {"episode_length": 12}, "eval": {"episodes": 1}, "train": {"epochs": 1}}


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, smoke_dataset):
    from omp_bench.run import train

    cfg = config.resolve("omp-dde", "metaworld-drawer-close", 0, "smoke",
                         config.deep_update(RUN_SETTINGS, {"data": {"dataset": str(smoke_dataset)}}))
    run_dir = tmp_path_factory.mktemp("onnx") / "run"
    assert train.train_run(cfg, run_dir, show_progress=False)["state"] == "done"
    return run_dir


def deploy(export: Path, *args) -> dict:
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "deploy.py"), str(export), *args],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "calls/s" in result.stdout
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_trained_run_exports_to_onnx_and_deploys_on_torch_and_onnxruntime(trained_run, cli):
    result = cli("export", "--onnx", trained_run)
    assert result.returncode == 0, result.stderr
    assert "onnxruntime matches torch to max |error|" in " ".join(result.stdout.split())
    export = rundir.export_dir(trained_run)
    record = json.loads((export / rundir.EXPORT_ONNX_CHECK).read_text())
    assert record["max_abs_error"] <= onnx_export.TOLERANCE and record["windows"] == onnx_export.CHECK_WINDOWS
    assert record["method"] == "omp-dde" and record["nfe"] == 1
    assert (export / rundir.EXPORT_ONNX).stat().st_size == record["bytes"]

    on_torch, on_onnx = deploy(export), deploy(export, "--onnx")
    for run in (on_torch, on_onnx):  # 12 steps of the 12-step episode: 4 calls of the smoke profile's 3 actions
        assert run["steps"] == 12 and run["calls"] == 4 and run["calls_per_s"] > 0
    assert (on_torch["runtime"], on_onnx["runtime"]) == ("torch", "onnxruntime")
    # the same seeded noise and episode: the two runtimes act alike
    assert abs(on_torch["mean_abs_action"] - on_onnx["mean_abs_action"]) < 1e-4


@pytest.mark.slow
def test_a_graph_that_differs_from_torch_is_refused_and_nothing_is_written(trained_run, tmp_path, monkeypatch):
    """The check can fail: a graph of weights 1% off the policy's differs by more than 1e-4 on the run's data."""
    import copy
    import shutil

    from omp_bench.core.errors import UserError

    run = Path(shutil.copytree(trained_run, tmp_path / "run"))
    for name in (rundir.EXPORT_ONNX, rundir.EXPORT_ONNX_CHECK):  # written there when the CLI test ran first
        (rundir.export_dir(run) / name).unlink(missing_ok=True)
    to_onnx = onnx_export.to_onnx

    def one_percent_off(policy, cfg, example):
        other = copy.deepcopy(policy)
        with torch.no_grad():
            for p in other.unet.parameters():
                p.mul_(1.01)
        return to_onnx(other, cfg, example)

    monkeypatch.setattr(onnx_export, "to_onnx", one_percent_off)
    with pytest.raises(UserError, match=r"onnxruntime differs from torch by .* > 0.0001 .*; nothing written"):
        onnx_export.export_run(run)
    assert not (rundir.export_dir(run) / rundir.EXPORT_ONNX).exists()
    assert not (rundir.export_dir(run) / rundir.EXPORT_ONNX_CHECK).exists()

def test_export_without_onnx_installed_says_how_to_install_it(tmp_path):
    """onnx missing (as without the extra): one line naming the extra, exit 2, nothing written."""
    (tmp_path / "run" / "export").mkdir(parents=True)
    (tmp_path / "run" / "export" / rundir.EXPORT_WEIGHTS).write_bytes(b"")
    code = ("import sys; sys.modules['onnx'] = None; sys.argv = ['omp-bench', 'export', '--onnx', 'run']; "
            "from omp_bench.cli import main; main()")
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "ONNX export needs onnx and onnxruntime (onnx is missing): pip install 'omp-bench[onnx]'" in \
        " ".join(result.stderr.split())
    assert sorted(p.name for p in (tmp_path / "run" / "export").iterdir()) == [rundir.EXPORT_WEIGHTS]


def test_deploy_refuses_a_run_whose_task_has_no_environment(tmp_path, trained_looking_policy):
    cfg, policy = trained_looking_policy("flowpolicy")
    policy.export(tmp_path / "export", {**cfg.to_dict(), "task": "robot-arm"})
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "deploy.py"), str(tmp_path / "export")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "no gymnasium environment 'omp_bench/robot-arm' (the run's task is 'robot-arm'): give --env ID" in \
        " ".join(result.stderr.split())
