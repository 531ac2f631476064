"""Adroit on gymnasium-robotics v1: clouds inside the references' crop, the DAPG experts, reproducible demos."""
import hashlib
from pathlib import Path

import numpy as np
import pytest

from omp_bench.envs import tasks
from omp_bench.core.config import EnvConfig
from omp_bench.envs.adroit import AdroitEnv
from omp_bench.core.errors import UserError

pytestmark = pytest.mark.slow

ACTION_DIMS = {"hammer": 26, "door": 28, "pen": 24}


@pytest.mark.parametrize("task", ["hammer", "door", "pen"])
def test_adroit_builds_and_renders_a_cloud_inside_its_crop(task):
    env = tasks.make_env(f"adroit-{task}", EnvConfig(), n_points=256)
    try:
        assert (env.action_dim, env.state_dim, env.n_points) == (ACTION_DIMS[task], 24, 256)
        # 200 simulator steps, action repeat 2; pen 100 steps (pen-v0's length in the references)
        assert env.episode_length == (50 if task == "pen" else 100)
        obs = env.reset(seed=1)
        pc = obs["point_cloud"]
        assert pc.shape == (256, 6) and pc.dtype == np.float32
        assert obs["agent_pos"].shape == (24,) and obs["agent_pos"].dtype == np.float32
        real = np.any(pc[:, :3] != 0, axis=1)
        assert real.sum() == 256, "more than 256 points survive every Adroit crop at 84 px"
        assert env.crop.mask(pc[:, :3].astype(np.float64)).all()
        # the crop removes the table top: nothing at the table plane, whose height is known per task
        table_z = {"hammer": -0.1, "door": -0.5, "pen": -0.8}[task]
        assert pc[:, 2].min() > table_z
        np.testing.assert_array_equal(env.reset(seed=1)["point_cloud"], pc)  # same seed, same observation
    finally:
        env.close()


@pytest.mark.parametrize("task", ["door", "hammer"])
def test_dapg_expert_succeeds_in_a_seeded_episode(task):
    env = AdroitEnv(task, n_points=64)
    try:
        env.reset(seed=7)
        flags = [env.step(env.expert_action()).success for _ in range(env.episode_length)]
        assert env.episode_success(flags) == 1.0  # goal achieved at the end (the references' rule)
        assert sum(flags) >= 10  # passes the demo filter
    finally:
        env.close()


def test_success_rules_and_bad_settings():
    env = AdroitEnv("door", n_points=16, success_rule="end")
    try:
        assert env.episode_success([True, True, False]) == 0.5
        assert env.episode_success([True, False, False]) == 0.0
        env.success_rule = "any"
        assert env.episode_success([True, False, False]) == 1.0
        env.reset(seed=0)
        a = env.expert_action()
        assert a.shape == (28,) and a.dtype == np.float32 and np.abs(a).max() <= 1.0
    finally:
        env.close()
    with pytest.raises(UserError, match="success_rule 'last'"):
        AdroitEnv("door", success_rule="last")
    with pytest.raises(UserError, match="multiple of action_repeat 2"):
        AdroitEnv("door", episode_length=201)


def test_action_repeat_counts_simulator_steps():
    env = AdroitEnv("pen", n_points=16, episode_length=12, action_repeat=3)
    try:
        assert env.episode_length == 4
        env.reset(seed=0)
        for _ in range(4):
            env.step(np.zeros(env.action_dim))
        with pytest.raises(RuntimeError, match="episode over"):
            env.step(np.zeros(env.action_dim))
    finally:
        env.close()


def _file_digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("task,length", [("adroit-door", 100), ("metaworld-drawer-close", 100)])
def test_demos_are_byte_identical_for_the_same_seed(task, length, tmp_path):
    from omp_bench.data.demos import DemoSettings, generate
    from omp_bench.data.zarr_io import read_dataset

    settings = DemoSettings(task=task, episodes=1, points=64, episode_length=length, seed=3)
    first, second = tmp_path / "a.zarr", tmp_path / "b.zarr"
    info = generate(settings, first)
    generate(settings, second)
    assert info["episode_seeds"] == [3]
    assert _file_digests(first) == _file_digests(second)
    keys = ("point_cloud", "state", "action", "img", "depth", "full_state")
    data, ends = read_dataset(first, keys)
    n = 50 if task.startswith("adroit") else 100  # Adroit: decisions of 2 simulator steps
    assert list(ends) == [n] and data["point_cloud"].shape == (n, 64, 6)
    if task.startswith("adroit"):
        assert data["state"].shape == (n, 24) and data["full_state"].shape == (n, 39)
        assert data["img"].shape == (n, 84, 84, 3) and data["depth"].shape == (n, 84, 84)


def test_show_draws_one_observation(tmp_path):
    from omp_bench.tools.show import show

    out = show("adroit-pen", tmp_path / "pen.png", points=128, steps=2)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    with pytest.raises(UserError, match="image format"):
        show("adroit-pen", tmp_path / "pen.gif")
