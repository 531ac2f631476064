"""One evaluation's episodes on gymnasium's AsyncVectorEnv, the policy batched across the environments.

Each of the N worker processes holds one `omp_bench/<task>` environment; a round resets all N with the next N
seeds of the evaluation's seed list (an input, so fresh-seed and video callers pass their own), steps them in lock
step (every episode has the same number of decisions) and feeds the policy one batch of N observation windows.
Per-episode results equal `evaluate.run_episode`'s: each episode draws its sampler noise from its own generator
seeded with its seed, exactly as one worker does, and its success is the task's own rule, computed in the worker.
The workers render only the observations that enter a window (run/window.py), told at each reset.
"""
from __future__ import annotations

import numpy as np
import torch

from omp_bench.run import window as obs_window
from omp_bench.run.env_worker import WorkerEnv, env_settings

OBS_KEYS = ("point_cloud", "agent_pos")


def worker_factories(cfg, workers: int) -> list[WorkerEnv]:
    """One environment factory per worker, importing no torch when a worker unpickles it (run/env_worker)."""
    return [WorkerEnv(cfg.task, env_settings(cfg)) for _ in range(workers)]


def make_vector_env(cfg, workers: int):
    from gymnasium.vector import AsyncVectorEnv, AutoresetMode

    fns = worker_factories(cfg, workers)
    # Spawned workers: forked ones hung at start (the parent's EGL and thread-pool state do not survive a fork).
    # A script that evaluates with workers > 1 therefore needs the usual `if __name__ == "__main__":` guard.
    # Resets are the caller's (each with its episode's seed), never automatic.
    return AsyncVectorEnv(fns, context="spawn", autoreset_mode=AutoresetMode.DISABLED)


def run_episodes(envs, policy, seeds: list[int], device, observe_every_step: bool = False) -> list[dict]:
    """Episodes of `seeds`, N at a time; the last round pads with repeats of its last seed (results dropped)."""
    n = envs.num_envs
    length = envs.get_attr("episode_length")[0]
    read = obs_window.read_steps(length, policy.n_obs_steps, policy.n_action_steps, every_step=observe_every_step)
    results: list[dict] = []
    policy.reset()
    for start in range(0, len(seeds), n):
        chunk = [int(s) for s in seeds[start:start + n]]
        padded = chunk + [chunk[-1]] * (n - len(chunk))
        results += _round(envs, policy, padded, length, device, read)[:len(chunk)]
    return results


def _round(envs, policy, seeds: list[int], length: int, device, read) -> list[dict]:
    n = len(seeds)
    obs, _ = envs.reset(seed=seeds, options={"observe": read})
    window = [obs] * policy.n_obs_steps
    generators = [torch.Generator(device=device).manual_seed(s) for s in seeds]
    returns = np.zeros(n)
    steps = 0
    while steps < length:
        batch = {k: torch.from_numpy(np.stack([o[k] for o in window], axis=1)).to(device) for k in OBS_KEYS}
        noise = torch.cat([torch.randn(1, policy.horizon, policy.action_dim, device=device, generator=g)
                           for g in generators])
        actions = policy.predict_action(batch, noise=noise)["action"].cpu().numpy()  # (n, Na, A)
        obs_window.check_chunk(actions.shape[1], policy.n_action_steps)
        for k in range(actions.shape[1]):
            if steps >= length:
                break
            obs, reward, _, truncated, info = envs.step(actions[:, k])
            window = window[1:] + [obs]  # zeros where not observed: such a step never reaches a window
            returns += reward
            steps += 1
    assert truncated.all(), "every episode of a round ends at the same step"
    return [{"seed": s, "success": float(info["episode_success"][i]), "success_steps": int(info["success_steps"][i]),
             "return": float(returns[i])} for i, s in enumerate(seeds)]
