"""Evaluation builds only the observations that enter the policy's window (run/window.py), with the same actions
and per-episode results as building every one; the gymnasium environment's per-step contract is unchanged."""
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch

from omp_bench.run.window import read_steps


def windows_read(length: int, n_obs: int, n_act: int) -> set[int]:
    """The observation indices that the evaluator's loop puts into a window at some decision (0 = the reset's)."""
    window, seen, s = deque([0] * n_obs, maxlen=n_obs), set(), 0
    while s < length:
        seen |= set(window)
        for _ in range(n_act):
            if s >= length:
                break
            s += 1
            window.append(s)
    return seen


@pytest.mark.parametrize("length, n_obs, n_act", [(10, 2, 3), (100, 2, 8), (9, 3, 1), (7, 1, 7), (5, 4, 2)])
def test_read_steps_are_exactly_the_observations_a_window_holds(length, n_obs, n_act):
    read = read_steps(length, n_obs, n_act)
    assert set(np.flatnonzero(read)) == windows_read(length, n_obs, n_act)
    assert read_steps(length, n_obs, n_act, every_step=True).all()


class RecordingPolicy:
    """A real policy whose every executed action chunk is kept, to compare two evaluations action by action."""

    def __init__(self, policy):
        self.policy, self.actions = policy, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def predict_action(self, *args, **kwargs):
        out = self.policy.predict_action(*args, **kwargs)
        self.actions.append(out["action"].detach().clone())
        return out


@pytest.fixture(scope="module")
def reach_policy():
    from omp_bench.bench.profiling import build
    from omp_bench.core.config import resolve

    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke", {"env": {"episode_length": 20}})
    torch.manual_seed(0)
    return cfg, build(cfg, "cpu").eval()  # untrained: its actions still depend on every cloud it reads


def both_ways(evaluator, policy, seeds):
    out = {}
    for every_step in (True, False):
        evaluator.observe_every_step = every_step
        recording = RecordingPolicy(policy)
        out[every_step] = evaluator.rollouts(recording, seeds), torch.cat(recording.actions)
    return out


def assert_same(out):
    (full, full_actions), (window, window_actions) = out[True], out[False]
    assert window == full  # seed, success, success steps and return, exactly
    assert torch.equal(window_actions, full_actions)
    assert len({round(e["return"], 6) for e in full}) == len(full)  # the episodes differ: a mix-up could not pass


def test_one_worker_builds_fewer_observations_with_the_same_actions(reach_policy):
    from omp_bench.run.evaluate import Evaluator

    cfg, policy = reach_policy
    evaluator = Evaluator(cfg, "cpu", workers=1)
    built = []
    observe = evaluator.env.observe
    evaluator.env.observe = lambda: built.append(1) or observe()
    try:
        out = both_ways(evaluator, policy, [3, 4])
    finally:
        evaluator.close()
    assert_same(out)
    per_episode = read_steps(20, cfg.horizon.n_obs_steps, cfg.horizon.n_action_steps).sum()  # 2 of every 3 + reset
    assert len(built) == 2 * 21 + 2 * per_episode and per_episode < 21


def test_parallel_workers_skip_too_with_the_same_actions(reach_policy):
    """The environment workers of a GPU's evaluation (run/vector_eval.py, the policy in this process, where its
    actions can be recorded), here on the CPU."""
    from omp_bench.run.env_worker import WorkerPool
    from omp_bench.run.evaluate import Evaluator

    cfg, policy = reach_policy
    evaluator = Evaluator(cfg, "cpu", workers=2, pool=WorkerPool(cfg, 2))
    try:
        out = both_ways(evaluator, policy, [3, 4, 5])  # the last round padded
    finally:
        evaluator.close()
    assert_same(out)


def test_the_gymnasium_env_observes_every_step_unless_told():
    import gymnasium

    import omp_bench  # noqa: F401  (registers the environments)

    env = gymnasium.make("omp_bench/metaworld-reach", points=32, episode_length=4, image_size=32)
    try:
        obs, _ = env.reset(seed=1)
        observed = [env.step(env.action_space.sample())[4]["observed"] for _ in range(4)]
        assert observed == [True] * 4
        read = [True, False, True, True, False]
        full = [env.reset(seed=1)[0]] + [env.step(np.full(4, 0.5, np.float32))[0] for _ in range(4)]
        skipped = [env.reset(seed=1, options={"observe": read})[0]]
        infos = []
        for _ in range(4):
            o, _, _, _, info = env.step(np.full(4, 0.5, np.float32))
            skipped.append(o)
            infos.append(info["observed"])
        assert infos == read[1:]
        for f, s, r in zip(full, skipped, read):
            for k in f:
                np.testing.assert_array_equal(s[k], f[k] if r else np.zeros_like(f[k]))
        with pytest.raises(ValueError, match="needs episode_length \\+ 1 = 5"):
            env.reset(seed=1, options={"observe": [True] * 4})
    finally:
        env.close()


class ThreadsSeen(RecordingPolicy):
    """The torch threads of each policy call made in this process (a worker's copy appends to its own list)."""

    seen: list = []

    def predict_action(self, *args, **kwargs):
        self.seen.append(torch.get_num_threads())
        return super().predict_action(*args, **kwargs)


def test_auto_workers_follow_the_cores_and_share_them_on_one_thread_each(reach_policy, monkeypatch):
    """eval.workers defaults to auto: one worker per core the run is given (before, one environment in the run's
    process while the other core idled). The workers start with one thread each, Mesa's renderer included
    (LP_NUM_THREADS=0); where the policy stays in the main process (vector_eval, a GPU's evaluation), it runs on one
    thread while they step, and the training gets its threads back afterwards. Fails on the code before
    core/cores.eval_workers and torch_threads."""
    from omp_bench.run.env_worker import WorkerPool
    from omp_bench.run.episode_pool import EpisodePool
    from omp_bench.run.evaluate import Evaluator

    cfg, policy = reach_policy
    assert cfg.eval.workers == "auto"
    monkeypatch.setenv("OMP_BENCH_CORES", "2")
    torch.set_num_threads(2)
    seen = ThreadsSeen.seen = []
    def one_thread_each(processes):
        assert len(processes) == 2
        for pid in (p.pid for p in processes):
            environ = dict(v.split("=", 1) for v in Path(f"/proc/{pid}/environ").read_text().split("\0") if "=" in v)
            assert (environ.get("LP_NUM_THREADS"), environ.get("OMP_NUM_THREADS")) == ("0", "1")

    try:
        for pool in (None, WorkerPool(cfg, 2)):  # the CPU's default (whole episodes in the workers), the GPU's
            evaluator = Evaluator(cfg, "cpu", pool=pool)
            try:
                assert evaluator.workers == 2
                assert isinstance(evaluator.env, EpisodePool if pool is None else WorkerPool)
                getattr(evaluator.env, "wait_ready", lambda: None)()  # a process being spawned shows no environ yet
                one_thread_each(evaluator.env.processes)
                evaluator.rollouts(policy if pool is None else ThreadsSeen(policy), [3, 4])
            finally:
                evaluator.close()
        assert set(seen) == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)  # the rest of the suite: one thread


def test_videos_recorded_in_the_workers_equal_those_of_one_environment(reach_policy, tmp_path):
    """On the CPU the workers run whole episodes (run/episode_pool.py) and write their recorded episodes' MP4s
    themselves: the same results and byte-identical videos as one environment in this process."""
    from omp_bench.run.evaluate import Evaluator

    cfg, policy = reach_policy
    out = {}
    for workers in (1, 2):
        evaluator = Evaluator(cfg, "cpu", workers=workers)
        try:
            folder = tmp_path / str(workers)
            folder.mkdir()
            out[workers] = evaluator.evaluate(policy, [3, 4, 5], videos=2, video_path=lambda s: folder / f"{s}.mp4")
        finally:
            evaluator.close()
    assert [Path(p).name for p in out[2]["videos"]] == ["3.mp4", "4.mp4"]
    for name in ("3.mp4", "4.mp4"):
        assert (tmp_path / "2" / name).read_bytes() == (tmp_path / "1" / name).read_bytes()
    assert out[2]["per_episode"] == out[1]["per_episode"] and out[2]["seeds"] == out[1]["seeds"]
