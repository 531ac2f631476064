"""The public way back from an export: `omp_bench.load_policy(run_dir / "export")` for every registered method."""
import subprocess
import sys

import pytest
import torch

from omp_bench.core.errors import UserError
from omp_bench.methods import registry as methods


def actions(policy, seed: int = 7) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    to = policy.n_obs_steps
    obs = {"point_cloud": torch.rand(2, to, 64, 3, generator=gen), "agent_pos": torch.rand(2, to, 9, generator=gen)}
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed))["action_pred"]


@pytest.mark.parametrize("method", methods.names())
def test_export_then_load_gives_the_same_actions_for_the_same_noise(tmp_path, method, trained_looking_policy):
    from omp_bench import load_policy

    cfg, policy = trained_looking_policy(method)
    policy.export(tmp_path / "export", cfg.to_dict())
    loaded = load_policy(tmp_path / "export")
    assert type(loaded.objective) is type(policy.objective) and loaded.nfe == policy.nfe
    assert torch.equal(actions(loaded), actions(policy))
    _, other = trained_looking_policy(method)  # the check can fail: other weights act otherwise
    assert not torch.equal(actions(other), actions(policy))


def test_an_export_written_before_a_rename_and_an_added_setting_still_loads(tmp_path, trained_looking_policy):
    """An MP1 export from before objective.adaptive_gamma became adaptive_p, and before train.drop_last existed,
    loads (through the same upgrade as run folders) and acts as it did."""
    from omp_bench import load_policy
    from omp_bench.core.store import atomic_write_yaml, load_yaml_safe

    cfg, policy = trained_looking_policy("mp1")
    policy.export(tmp_path / "export", cfg.to_dict())
    old = load_yaml_safe(tmp_path / "export" / "config.yaml")
    old["objective"]["adaptive_gamma"] = old["objective"].pop("adaptive_p")
    del old["train"]["drop_last"]
    atomic_write_yaml(tmp_path / "export" / "config.yaml", old)
    loaded = load_policy(tmp_path / "export")
    assert loaded.objective.settings.adaptive_p == cfg.objective["adaptive_p"]
    assert torch.equal(actions(loaded), actions(policy))


def test_loading_a_folder_that_is_not_an_export_is_a_clear_error(tmp_path):
    from omp_bench import load_policy

    with pytest.raises(UserError, match="not a policy export"):
        load_policy(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"not safetensors")
    (tmp_path / "config.yaml").write_text("method: mp1\n")
    with pytest.raises(UserError, match="corrupt"):
        load_policy(tmp_path)


def test_import_omp_bench_stays_light():
    code = "import sys, omp_bench; omp_bench.__version__; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
