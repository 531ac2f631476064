"""Every point-cloud task as a gymnasium environment, and one evaluation's episodes on gymnasium's AsyncVectorEnv
with the policy batched across the environments, equal to one worker's."""
import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch

import omp_bench  # noqa: F401  (registers the environments)
from omp_bench.envs import tasks


@pytest.mark.parametrize("order", ["omp_bench, gymnasium", "gymnasium, omp_bench",
                                   "omp_bench.envs.gymnasium_env, gymnasium"])
def test_import_registers_every_task_without_importing_a_simulator(order):
    code = (f"import sys; import {order}; ids = [k for k in gymnasium.registry if k.startswith('omp_bench/')];"
            "print(len(ids), 'torch' in sys.modules, 'mujoco' in sys.modules, 'metaworld' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == [str(len(tasks.registry())), "False", "False", "False"], out.stderr


def test_import_omp_bench_alone_does_not_import_gymnasium():
    code = "import sys, omp_bench.cli; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.split() == ["False"], out.stderr


def test_an_unknown_task_is_refused_by_name():
    from omp_bench.core.errors import UserError
    from omp_bench.envs import gymnasium_env

    with pytest.raises(UserError, match="metaworld-pushh"):
        gymnasium_env.make("metaworld-pushh")
    with pytest.raises(gymnasium.error.NameNotFound):  # gymnasium's own message, with a suggestion
        gymnasium.make("omp_bench/metaworld-pushh")


def _paper_tasks() -> list[str]:
    from omp_bench.sweep.suites import load_suite

    return load_suite("paper").tasks


@pytest.mark.slow
@pytest.mark.parametrize("task", _paper_tasks())
def test_every_paper_task_passes_gymnasiums_env_checker(task):
    from gymnasium.utils.env_checker import check_env

    # small clouds, images and episodes: what is checked is the API, not the policy's input
    env = gymnasium.make(f"omp_bench/{task}", points=32, episode_length=4, image_size=32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # check_env's warnings (bounds, determinism, dtypes) fail the test
        # its close check builds a second environment; closing this one twice below checks the same thing
        check_env(env.unwrapped, skip_close_check=True)
    assert set(env.observation_space.spaces) == {"point_cloud", "agent_pos"}
    assert env.action_space.shape == (tasks.dims(task)[0],)
    env.close()
    env.close()  # closing twice is allowed


class HandToGoalBox:
    """A scripted Meta-World reach policy, for evaluations that succeed in some episodes and fail in others: the hand
    moves over the middle of reach's goal box, then down through it, plus 0.2 x the episode's sampler noise (so the
    per-episode generators matter as they do for a network). It reads agent_pos only, never the goal: whether an
    episode succeeds depends on where its seed put the goal."""

    TARGET = (0.0, 0.85, 0.05)  # reach-v3's goal box: x [-0.1, 0.1], y [0.8, 0.9], z [0.05, 0.3]

    def __init__(self, cfg, noise: float = 0.2):
        h = cfg.horizon
        self.horizon, self.n_obs_steps, self.n_action_steps = h.horizon, h.n_obs_steps, h.n_action_steps
        self.action_dim, self.noise = 4, noise

    def reset(self) -> None:
        pass

    def predict_action(self, obs: dict, generator=None, noise=None) -> dict:
        hand = obs["agent_pos"][:, -1, :3]
        b = hand.shape[0]
        if noise is None:  # one worker: drawn from the episode's generator, as Policy.predict_action does
            noise = torch.randn(b, self.horizon, self.action_dim, generator=generator)
        err = torch.tensor(self.TARGET) - hand
        over_the_box = err[:, :2].norm(dim=1, keepdim=True) < 0.02
        move = (10 * torch.where(over_the_box, err, torch.cat([err[:, :2], torch.zeros(b, 1)], 1))).clamp(-1, 1)
        action = torch.cat([move, torch.zeros(b, 1)], 1)[:, None] + self.noise * noise[:, :self.n_action_steps]
        return {"action": action}


@pytest.mark.slow
def test_parallel_evaluation_equals_one_worker():
    """Same seeds, successes, success steps and returns, exactly: every episode runs the policy at batch 1 with its
    own generator, whichever worker it lands on (before run/vector_eval's pipelined workers the policy ran at batch
    N, whose matrix-matrix kernels agreed with batch 1's only to ~1e-6). Once with an untrained network (which never
    succeeds) and once with a scripted policy that succeeds in some episodes."""
    from omp_bench.bench.profiling import build
    from omp_bench.core.config import resolve
    from omp_bench.run.env_worker import WorkerPool
    from omp_bench.run.evaluate import Evaluator

    cfg = resolve("omp-dde", "metaworld-reach", 0, "smoke", {"env": {"episode_length": 40}})
    torch.manual_seed(0)
    policies = {"network": build(cfg, "cpu").eval(), "scripted": HandToGoalBox(cfg)}
    seeds = [7, 10, 11]  # 3 episodes on 2 workers: one worker runs two
    results = {}
    for way in ("one", "episodes in workers", "environments in workers"):  # the CPU's and a GPU's parallel way
        pool = WorkerPool(cfg, 2) if way == "environments in workers" else None
        evaluator = Evaluator(cfg, "cpu", workers=1 if way == "one" else 2, pool=pool)
        try:
            for name, policy in policies.items():
                results[name, way] = evaluator.rollouts(policy, seeds)
        finally:
            evaluator.close()
    for name in policies:
        serial = results[name, "one"]
        assert results[name, "episodes in workers"] == serial, name
        assert results[name, "environments in workers"] == serial, name
        # the three episodes differ from each other: a seed mix-up could not pass
        assert len({round(e["return"], 3) for e in serial}) == 3, name
    # a success hard-coded to 0 (or 1) in either evaluator could not pass
    assert [e["success"] for e in results["scripted", "one"]] == [1.0, 0.0, 1.0]


def test_eval_workers_below_one_is_refused_before_anything_runs(tmp_path):
    from omp_bench.core.errors import UserError
    from omp_bench.run import reeval

    with pytest.raises(UserError, match="--workers must be at least 1, not 0"):
        reeval.reevaluate(tmp_path, episodes=2, workers=0)


def test_eval_workers_leave_the_config_hash_alone():
    from omp_bench.core.config import resolve

    base = resolve("omp-dde", "metaworld-reach", 0, "smoke")
    assert base.eval.workers == "auto"  # one per core the run is given (before: 1, which earlier folders hold)
    for workers in (1, 4):
        assert resolve("omp-dde", "metaworld-reach", 0, "smoke", {"eval": {"workers": workers}}).config_hash() == \
            base.config_hash()


def test_a_script_that_never_closes_its_env_exits_quietly(tmp_path):
    """Issue 24.7: without env.close(), MuJoCo's Renderer.__del__ ran after EGL's teardown at interpreter exit and
    printed two "'NoneType' object has no attribute 'eglGetCurrentContext'" tracebacks."""
    script = tmp_path / "forgets_close.py"
    script.write_text(
        "import gymnasium\nimport omp_bench.envs\n"
        "env = gymnasium.make('omp_bench/metaworld-drawer-close')\n"
        "env.reset(seed=0)\n"
        "for _ in range(3):\n    env.step(env.action_space.sample())\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MUJOCO_GL": "egl"})
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
