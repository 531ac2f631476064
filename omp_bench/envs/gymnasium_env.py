"""Every point-cloud task as a gymnasium environment: `gymnasium.make("omp_bench/metaworld-push")`.

Registered on `import omp_bench` with entry-point strings (`register_all`), so registering imports neither MuJoCo
nor Meta-World; an environment is built only by `gymnasium.make`. Observations are a Dict of `point_cloud`
(points x 6: xyz in the task's cloud frame, rgb in [0, 1]; zero-padded rows when fewer points survive the crop)
and `agent_pos`; actions are the task's [-1, 1] box. An episode is `episode_length` policy decisions and then
truncates (success never terminates it, as in the references' evaluation); `info["success"]` is the step's flag and
the last step's `info["episode_success"]` the episode's success by the task's rule (`env.success_rule`).

Every step returns its observation unless the caller says otherwise: `reset(options={"observe": read})`, with read
(episode_length + 1 booleans, the reset's observation first) marking the observations it will read, makes the other
steps skip the render and the cloud and return zeros with `info["observed"] = False` (the evaluator's choice,
run/window.py). The schedule lasts one episode.
"""
from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

NAMESPACE = "omp_bench"
# agent_pos bound: hand positions (metres) and joint angles (radians) lie far inside it in every task
STATE_BOUND = 10.0


def env_id(task: str) -> str:
    return f"{NAMESPACE}/{task}"


def register_all() -> None:
    """Register every task of `omp_bench.envs.tasks` (idempotent)."""
    from omp_bench.envs import tasks

    for name in tasks.registry():
        if env_id(name) not in gymnasium.registry:
            gymnasium.register(env_id(name), entry_point="omp_bench.envs.gymnasium_env:PointCloudTaskEnv",
                               kwargs={"task": name}, disable_env_checker=True)


def make(task: str, **kwargs) -> gymnasium.Env:
    """gymnasium.make of a task by its omp-bench name; importable by name, so AsyncVectorEnv workers can use it."""
    from omp_bench.envs import tasks

    spec = tasks.get(task)  # an unknown name: a one-line error naming the allowed ones
    if spec.family == "gym":  # a plugin task is a gymnasium env already: adapted here, not registered again
        return PointCloudTaskEnv(task, **kwargs)
    register_all()
    return gymnasium.make(env_id(task), **kwargs)


def task_spaces(task: str, points: int, crop) -> tuple[spaces.Dict, spaces.Box]:
    """(observation space, action space) of a task whose clouds are cropped to `crop` (a pointcloud.CropBox)."""
    from omp_bench.envs import tasks

    action_dim, state_dim = tasks.dims(task)
    # xyz within the crop box (and 0, the padding), rgb in [0, 1]
    low = np.concatenate([np.minimum(crop.low, 0.0), np.zeros(3)]).astype(np.float32)
    high = np.concatenate([np.maximum(crop.high, 0.0), np.ones(3)]).astype(np.float32)
    observation_space = spaces.Dict({
        "point_cloud": spaces.Box(np.tile(low, (points, 1)), np.tile(high, (points, 1)), dtype=np.float32),
        "agent_pos": spaces.Box(-STATE_BOUND, STATE_BOUND, (state_dim,), dtype=np.float32)})
    return observation_space, spaces.Box(-1.0, 1.0, (action_dim,), dtype=np.float32)


class SpacesOnly(gymnasium.Env):
    """A built-in task's spaces and nothing else: what AsyncVectorEnv reads from the environment it builds in the
    parent process (and closes at once), so that process builds no simulator and no renderer (run/env_worker.py).
    The crop is the task's own (tasks.crop_box), the one its environment crops to."""

    metadata = {"render_modes": []}

    def __init__(self, task: str, points: int = 512, pc_frame: str = "reference", **_settings):
        from omp_bench.envs import tasks

        self.observation_space, self.action_space = task_spaces(task, points, tasks.crop_box(task, pc_frame))


class PointCloudTaskEnv(gymnasium.Env):
    metadata = {"render_modes": []}

    def __init__(self, task: str, points: int = 512, episode_length: int | None = None, image_size: int | None = None,
                 success_rule: str | None = None, action_repeat: int | None = None, pc_frame: str = "reference",
                 n_obs_steps: int | None = None, n_action_steps: int | None = None):
        """Settings as a run's `env` section (None: the task's defaults); n_obs_steps / n_action_steps: the
        policy's chunking, which Meta-World's `reference` success rule reads."""
        from types import SimpleNamespace

        from omp_bench.core.config import EnvConfig
        from omp_bench.envs import tasks

        cfg = EnvConfig(episode_length=episode_length, points=points, image_size=image_size,
                        success_rule=success_rule, action_repeat=action_repeat, pc_frame=pc_frame)
        chunking = None if n_obs_steps is None or n_action_steps is None else \
            SimpleNamespace(n_obs_steps=n_obs_steps, n_action_steps=n_action_steps)
        self.task = task
        self.env = tasks.make_env(task, cfg, n_points=points, horizon=chunking)
        self.episode_length = self.env.episode_length  # policy decisions per episode
        self.observation_space, self.action_space = task_spaces(task, points, self.env.crop)
        self._flags: list[bool] = []
        self._read = None  # this episode's observe schedule (None: every step)
        self._blank = {k: np.zeros(space.shape, space.dtype) for k, space in self.observation_space.spaces.items()}

    def _obs(self, raw: dict) -> dict:
        return {"point_cloud": raw["point_cloud"], "agent_pos": raw["agent_pos"]}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # the task's layout is a function of the episode seed; without one, a seed is drawn from np_random
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        self._flags = []
        self._read = None if options is None or options.get("observe") is None else \
            np.asarray(options["observe"], dtype=bool)
        if self._read is not None and self._read.shape != (self.episode_length + 1,):
            raise ValueError(f"options['observe'] has {self._read.size} entries; it needs episode_length + 1 = "
                             f"{self.episode_length + 1} (the reset's observation first)")
        return self._obs(self.env.reset(episode_seed)), {"episode_seed": episode_seed}

    def step(self, action):
        observe = self._read is None or bool(self._read[len(self._flags) + 1])
        step = self.env.step(np.asarray(action), observe=observe)
        self._flags.append(step.success)
        truncated = len(self._flags) >= self.episode_length
        info = {"success": step.success, "observed": observe}
        if truncated:
            info["episode_success"] = float(self.env.episode_success(self._flags))
            info["success_steps"] = int(sum(self._flags))
        return (self._obs(step.obs) if observe else self._blank), step.reward, False, truncated, info

    # -- the evaluator's calls (run/vector_eval.py): an episode driven one action chunk per round trip --------------
    def begin_episode(self, seed: int, observe=None, frame: bool = False) -> dict:
        """reset(seed, options={"observe": observe}) -> {"obs": its observation, "frame": the colour image or None}."""
        obs, _ = self.reset(seed=seed, options=None if observe is None else {"observe": observe})
        return {"obs": obs, "frame": self.env.color_frame() if frame else None}

    def step_chunk(self, actions, frames: bool = False) -> dict:
        """step() each action of a chunk in turn, stopping where the episode ends: the observations (None where not
        observed), each step's reward and success flag, the colour image after each step (frames=True), and
        the last step's info (which holds the episode's success once it ends)."""
        out = {"obs": [], "reward": [], "success": [], "frames": [], "info": {}, "done": False}
        for action in actions:
            obs, reward, _, truncated, info = self.step(action)
            out["obs"].append(obs if info["observed"] else None)
            out["reward"].append(reward)  # summed by the caller, in order: the same float as one step at a time
            out["success"].append(info["success"])
            if frames:
                out["frames"].append(self.env.color_frame())
            out["info"], out["done"] = info, truncated
            if truncated:
                break
        return out

    def close(self):
        if self.env is not None:
            self.env.close()
            self.env = None


register_all()  # the import hook leaves it to this line when this module is what first imports gymnasium
