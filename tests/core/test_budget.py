"""core/budget.py: the parameter count from the architecture equals the real model's, and the paper's budget."""
from __future__ import annotations

import pytest

from omp_bench.core import budget, config
from omp_bench.envs import tasks
from omp_bench.methods import registry


@pytest.mark.parametrize("method, task, profile, overrides", [
    ("omp-dde", "metaworld-reach", "paper", {}),  # the paper UNet, with the r embedding: 255.27 M
    ("dp3", "adroit-door", "quick", {}),  # no r embedding, Adroit's dimensions
    ("simple-dp3", "metaworld-reach", "paper", {}),  # its own network defaults
    ("mp1", "adroit-pen", "smoke", {"network": {"use_pc_color": True, "blocks_per_stage": 2, "mid_blocks": 0,
                                                "kernel_size": 3, "state_mlp_dims": [32]}}),
])
def test_the_parameter_count_is_the_real_models(method, task, profile, overrides):
    from omp_bench.model.policy import build_policy

    cfg = config.resolve(method, task, 0, profile, overrides)
    action_dim, state_dim = tasks.dims(task)
    policy = build_policy(cfg, action_dim, state_dim, "meta")  # no memory: only the shapes
    params = list(policy.parameters())
    assert budget.policy_parameters(cfg, action_dim, state_dim, registry.get(method).uses_r) == \
        (sum(p.numel() for p in params), len(params))
    assert len(policy.state_dict()) - len(params) == budget.NORMALISER_TENSORS


def test_every_method_says_whether_its_unet_embeds_r():
    for name in registry.names():
        spec = registry.get(name)
        assert spec.uses_r is spec.objective_class().uses_r, name


def test_the_paper_runs_budget():
    """latest.pt: four float32 copies of 255.3 M weights; the end: five float16 policies, one of them the export
    (six when the last evaluation ranks outside the top 5); a resume on a GPU reads latest.pt into host memory."""
    cfg = config.resolve("omp-dde", "metaworld-reach", 0, "paper")
    b = budget.run_budget(cfg)
    assert b.parameters == 255_270_020 and b.evaluations == 6 and b.kept_policies == 5
    assert b.latest_bytes == pytest.approx(16 * b.parameters, rel=1e-3)
    assert b.policy_bytes == pytest.approx(2 * b.parameters, rel=1e-3)
    assert b.final_bytes == pytest.approx(5 * b.policy_bytes, rel=1e-3) and b.final_bytes < 3e9
    assert b.final_worst_bytes == pytest.approx(6 * b.policy_bytes, rel=1e-3)
    assert b.running_bytes > 2 * b.latest_bytes  # the old latest.pt and its replacement, for a moment
    assert b.resume_host_bytes > b.latest_bytes
    assert budget.slurm_mem_gb(b.resume_host_bytes) == 8
    # float32 and the whole latest.pt kept: four copies in latest.pt, five float32 policies (one the export)
    full = budget.run_budget(config.resolve("omp-dde", "metaworld-reach", 0, "paper", {"train": {
        "kept_precision": "float32", "keep_resume_state": True}}))
    assert full.final_bytes == pytest.approx(9 * 4 * b.parameters, rel=1e-3)


def test_a_sweep_multiplies_shared_templates():
    cfg = config.resolve("omp-dde", "metaworld-reach", 0, "smoke")
    other = config.resolve("dp3", "adroit-door", 0, "smoke")
    sweep = budget.sweep_budget([(cfg, cfg.task)] * 3 + [(other, other.task)])
    one, two = budget.run_budget(cfg), budget.run_budget(other)
    assert sweep.runs == 4 and sweep.final_bytes == 3 * one.final_bytes + two.final_bytes
    assert sweep.largest == max(one, two, key=lambda b: b.final_bytes)
    assert budget.size(3_064_000_000) == "3.06 GB" and budget.size(1_430_000_000_000) == "1.43 TB"


def test_a_family_template_is_budgeted_for_each_runs_own_task():
    """A sweep's plan shares one template among a family's tasks; their action and state sizes change the network
    (the dry run named 255.3 or 255.4 M by which Adroit task had resolved the template first)."""
    hammer = config.resolve("omp-dde", "adroit-hammer", 0, "smoke")
    door = budget.run_budget(config.resolve("omp-dde", "adroit-door", 0, "smoke"))
    assert door.parameters != budget.run_budget(hammer).parameters
    assert budget.sweep_budget([(hammer, "adroit-door")]).largest == door
