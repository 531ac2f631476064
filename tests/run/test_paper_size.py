"""A paper-size run (the 255 M-parameter UNet of the `paper` profile) on the CPU: a few steps at a small batch, two
one-episode evaluations (epoch 0 and the last), and the folder it leaves against core/budget.py's estimate and the
3 GB a finished paper-size run may hold.

Opt-in (OMP_BENCH_PAPER_SIZE_TESTS=1, which .ci/run sets; 67 s on the 2-core CPU): about 10 GB of host memory and 9 GB of disk while it
runs. tests/run/test_keep.py checks the same accounting on the smoke network in every CI run; the numbers of the
last run by hand are in docs/results.md ("Disk per run").
"""
from __future__ import annotations

import os
import time

import pytest
import torch

from omp_bench.core import budget, config, rundir
from omp_bench.run import keep, train

ENABLED = os.environ.get("OMP_BENCH_PAPER_SIZE_TESTS") == "1"
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not ENABLED, reason="a paper-size run: set OMP_BENCH_PAPER_SIZE_TESTS=1")]

SHORT = {"train": {"epochs": 1, "steps_per_epoch": 2, "batch_size": 4, "warmup_steps": 1, "eval_every": 1,
                   "log_every": 1},
         "eval": {"episodes": 1}, "env": {"episode_length": 12, "points": 256}}


def test_a_paper_size_run_ends_within_3_gb_as_estimated(tmp_path, smoke_dataset):
    cfg = config.resolve("omp-dde", "metaworld-drawer-close", 0, "paper",
                         config.deep_update(SHORT, {"data": {"dataset": str(smoke_dataset)}}))
    assert cfg.network.down_dims == [512, 1024, 2048]
    estimate = budget.run_budget(cfg)
    run_dir = tmp_path / "run"
    while_running = {}

    def at_the_last_evaluation(kind, **kw):
        if kind == "eval" and kw["epoch"] == cfg.epochs:  # latest.pt and the top-k written, the end not begun
            while_running["bytes"] = budget.folder_bytes(run_dir)

    t0 = time.perf_counter()
    status = train.train_run(cfg, run_dir, show_progress=False, on_event=at_the_last_evaluation)
    seconds = time.perf_counter() - t0
    measured = budget.folder_bytes(run_dir)
    print(f"\npaper-size run: {estimate.parameters} parameters, {seconds:.0f} s; at the last evaluation "
          f"{while_running['bytes']} bytes (latest.pt {estimate.latest_bytes} estimated); at the end {measured} "
          f"bytes, estimated {estimate.final_bytes}")
    for path in sorted(run_dir.rglob("*")):
        if path.is_file():
            print(f"  {path.relative_to(run_dir)}: {path.stat().st_size}")
    assert status["state"] == "done" and measured <= 3e9
    assert measured == pytest.approx(estimate.final_bytes, rel=0.01)
    assert while_running["bytes"] == pytest.approx(
        estimate.latest_bytes + estimate.kept_policies * estimate.policy_bytes, rel=0.01)
    t0 = time.perf_counter()
    assert train.train_run(cfg, run_dir, show_progress=False)["state"] == "done" and keep.is_finished(run_dir)
    print(f"a rerun of the finished run: {time.perf_counter() - t0:.1f} s, nothing trained")


def test_float16_kept_weights_move_the_paper_networks_actions_little(smoke_dataset):
    """The policy's actions with its weights rounded to float16 (train.kept_precision) against float32: randomly
    initialised paper network (seeded), the smoke demos' normalisers and observations, the same starting noise."""
    from omp_bench.data.replay import SequenceDataset
    from omp_bench.model.policy import build_policy

    cfg = config.resolve("omp-dde", "metaworld-drawer-close", 0, "paper")
    h = cfg.horizon
    ds = SequenceDataset(smoke_dataset, h.horizon, h.n_obs_steps, h.n_action_steps)
    torch.manual_seed(0)
    policy = build_policy(cfg, ds.action_dim, ds.state_dim, "cpu").eval()
    policy.fit_normalizers(ds.action, ds.state, ds.point_cloud)
    batch = ds.epoch(8, torch.Generator().manual_seed(0), drop_last=False)
    obs = next(iter(batch))["obs"]
    noise = torch.randn(8, h.horizon, ds.action_dim, generator=torch.Generator().manual_seed(1))
    full = policy.predict_action(obs, noise=noise)["action_pred"]
    policy.load_state_dict(keep.kept_state(policy, "float16"))
    rounded = policy.predict_action(obs, noise=noise)["action_pred"]
    normalise = policy.norm["action"].normalize  # the demos' range of each dimension -> [-1, 1]
    moved = (normalise(rounded) - normalise(full)).abs().amax().item() / 2
    size = normalise(full).abs().amax().item()
    print(f"\nfloat16 weights: the largest action change is {moved:.2e} of the demos' range (the float32 "
          f"actions reach {size:.2f} in [-1, 1] units)")
    assert moved < 1e-2
