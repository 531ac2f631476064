"""One seeded evaluation episode of a policy on one environment, the one piece every evaluator runs: the
one-environment evaluator (run/evaluate.py), the CPU's workers (run/episode_pool.py, each in its process) and, for
its policy calls and results, the GPU's pipelined workers (run/vector_eval.py).

The observation window holds the last n_obs_steps observations (the first one repeated at reset, like the
references' multi-step wrapper); each policy call executes n_action_steps actions. Only the observations that enter
a window are rendered (run/window.py); `observe_every_step` renders every one, with the same actions and results.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch

from omp_bench.run import window as obs_window


def _window_tensor(window: deque, device) -> dict:
    return {k: torch.from_numpy(np.stack([o[k] for o in window]))[None].to(device) for k in ("point_cloud",
                                                                                          "agent_pos")}


def next_chunk(policy, window: deque, generator: torch.Generator, device) -> np.ndarray:
    """The policy's next action chunk (n_action_steps, A) for one episode's observation window, its sampler noise
    from the episode's own generator: the one policy call of every evaluator (one environment or many)."""
    with torch.inference_mode():  # the same kernels as no_grad, less bookkeeping per op (7% of a smoke call)
        actions = policy.predict_action(_window_tensor(window, device), generator=generator)["action"][0]
    obs_window.check_chunk(len(actions), policy.n_action_steps)
    return actions.cpu().numpy()


def episode_result(seed: int, success: float, success_steps: int, rewards: list[float]) -> dict:
    ret = 0.0
    for reward in rewards:  # in step order, so every evaluator sums the same float
        ret += reward
    return {"seed": int(seed), "success": float(success), "success_steps": int(success_steps), "return": ret}


def run_episode(env, policy, seed: int, device, recorder=None, observe_every_step: bool = False) -> dict:
    """One seeded episode; a `video.EpisodeRecorder` also gets the colour frame of every step (rendered apart from
    the observation, so recording does not change which observations are built)."""
    read = obs_window.read_steps(env.episode_length, policy.n_obs_steps, policy.n_action_steps,
                                 every_step=observe_every_step)
    obs = env.reset(seed)
    policy.reset()
    window = deque([obs] * policy.n_obs_steps, maxlen=policy.n_obs_steps)
    generator = torch.Generator(device=device).manual_seed(int(seed))
    flags: list[bool] = []
    rewards: list[float] = []
    if recorder:
        recorder.frame(env.color_frame(), 0, 0, False, False)
    chunk = 0
    while len(flags) < env.episode_length:
        actions = next_chunk(policy, window, generator, device)
        chunk += 1
        for i, action in enumerate(actions):
            if len(flags) >= env.episode_length:
                break
            step = env.step(action, observe=bool(read[len(flags) + 1]))  # obs None: never in a window
            window.append(step.obs)
            flags.append(step.success)
            rewards.append(step.reward)
            if recorder:
                recorder.frame(env.color_frame(), len(flags), chunk, i == 0, step.success)
    return episode_result(seed, env.episode_success(flags), sum(flags), rewards)
