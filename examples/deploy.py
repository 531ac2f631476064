"""Run an exported omp-bench policy in a control loop, the way a robot would, and measure its call rate.

    python examples/deploy.py RUN/export                       # on the run's own task as the stand-in robot
    python examples/deploy.py RUN/export --onnx                # the same loop on onnxruntime (export --onnx first)
    python examples/deploy.py RUN/export --env omp_bench/metaworld-reach --steps 200 --seed 3
    (a plugin task's run, gym:<module>:<env id>, runs on its own environment, the module importable)

The policy sees a rolling window of the last n_obs_steps observations (the first one repeated at reset, as
omp-bench's evaluation does) and returns a chunk of n_action_steps actions, executed one per control step before
the next call. Any gymnasium environment with omp-bench's observation Dict (point_cloud P x C, agent_pos) and a
[-1, 1] action box stands in for the robot; on a real robot, `reset` and `step` are its own driver's calls.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import deque
from pathlib import Path

import gymnasium
import numpy as np
import torch

from omp_bench import load_policy
from omp_bench.envs import gym_tasks, gymnasium_env


class ChunkedController:
    """The loop's policy side: the observation window, the queue of actions still to execute, the call times."""

    def __init__(self, policy, onnx_session=None, seed: int = 0):
        self.policy = policy
        self.onnx_session = onnx_session  # None: the torch policy
        self.generator = torch.Generator().manual_seed(seed)  # the sampler's noise: a seeded, replayable loop
        self.window: deque = deque(maxlen=policy.n_obs_steps)
        self.queue: deque = deque()
        self.call_seconds: list[float] = []

    def reset(self, obs: dict) -> None:
        self.window.extend([obs] * self.policy.n_obs_steps)
        self.queue.clear()

    def observe(self, obs: dict) -> None:
        self.window.append(obs)

    def act(self) -> np.ndarray:
        """The next action: from the queue, or from a new policy call on the window when the queue is empty."""
        if not self.queue:
            obs = {k: torch.from_numpy(np.stack([o[k] for o in self.window]).astype(np.float32))[None]
                   for k in ("point_cloud", "agent_pos")}
            noise = torch.randn(1, self.policy.horizon, self.policy.action_dim, generator=self.generator)
            start = time.perf_counter()
            if self.onnx_session is None:
                actions = self.policy.predict_action(obs, noise=noise)["action"][0].numpy()
            else:
                from omp_bench.model.onnx_export import run_session

                actions = run_session(self.onnx_session, obs, noise)["action"][0]
            self.call_seconds.append(time.perf_counter() - start)
            self.queue.extend(actions)
        return self.queue.popleft()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export", type=Path, help="a run's export folder (RUN/export)")
    parser.add_argument("--env", help="gymnasium id of the stand-in robot (default: omp_bench/<the run's task>)")
    parser.add_argument("--steps", type=int, help="control steps (default: one episode of the run's length)")
    parser.add_argument("--seed", type=int, default=0, help="episode and noise seed")
    parser.add_argument("--onnx", action="store_true", help="run export/policy.onnx on onnxruntime")
    parser.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    policy = load_policy(args.export)
    cfg = policy.config
    session = None
    if args.onnx:
        from omp_bench.model.onnx_export import onnx_policy_session

        session = onnx_policy_session(args.export, args.threads)
    env_id = args.env or f"omp_bench/{cfg.task}"
    sizes = dict(points=cfg.env.points, episode_length=cfg.env.episode_length, n_obs_steps=policy.n_obs_steps,
                 n_action_steps=policy.n_action_steps)
    if args.env is None and gym_tasks.is_plugin(cfg.task):
        # a plugin task (docs/tasks.md): its own environment, its clouds brought to the run's points as evaluation
        # brings them (its module imported by the task's name)
        env = gymnasium_env.make(cfg.task, **sizes)
    else:
        if env_id not in gymnasium.registry:  # a dataset without a simulator, a typo
            parser.error(f"no gymnasium environment {env_id!r} (the run's task is {cfg.task!r}): give --env ID, your "
                         f"robot's environment, with its module imported where gymnasium can find it")
        # omp-bench's own tasks take the run's sizes; another environment is built as its author registered it
        env = gymnasium.make(env_id, **(sizes if env_id.startswith("omp_bench/") else {}))
    steps = args.steps or getattr(env.unwrapped, "episode_length", None) or env.spec.max_episode_steps or 200
    controller = ChunkedController(policy, session, args.seed)
    obs, _ = env.reset(seed=args.seed)
    controller.reset(obs)
    successes, executed = [], []
    loop_start = time.perf_counter()
    for _ in range(steps):
        action = controller.act()
        executed.append(action)
        # a robot's driver is given actions inside its box (omp-bench's environments clip them themselves)
        obs, _, terminated, truncated, info = env.step(np.clip(action, env.action_space.low, env.action_space.high))
        successes.append(bool(info.get("success", False)))
        if terminated or truncated:
            obs, _ = env.reset()
            controller.reset(obs)
        else:
            controller.observe(obs)
    loop_seconds = time.perf_counter() - loop_start
    env.close()

    call_ms = statistics.median(controller.call_seconds) * 1e3
    summary = {"runtime": "onnxruntime" if args.onnx else "torch", "method": cfg.method, "steps": steps,
               "calls": len(controller.call_seconds), "median_call_ms": round(call_ms, 3),
               "calls_per_s": round(1e3 / call_ms, 1), "actions_per_s": round(policy.n_action_steps * 1e3 / call_ms, 1),
               "loop_steps_per_s": round(steps / loop_seconds, 1), "success_steps": sum(successes),
               "mean_abs_action": float(np.abs(np.asarray(executed)).mean())}
    print(f"{summary['runtime']} {cfg.method}: {summary['calls']} calls of {policy.n_action_steps} actions over "
          f"{steps} steps; policy call {call_ms:.2f} ms median = {summary['calls_per_s']} calls/s, "
          f"{summary['actions_per_s']} actions/s; the whole loop (environment included) "
          f"{summary['loop_steps_per_s']} steps/s; {summary['success_steps']} steps with success")
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
