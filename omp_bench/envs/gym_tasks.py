"""Task plugins: any gymnasium environment that speaks omp-bench's observation and action contract is a task.

    --tasks gym:<env id>             an id gymnasium already knows, or one a module of the `omp_bench.tasks`
                                     entry-point group registers when imported
    --tasks gym:<module>:<env id>    the module that registers it, imported first (as gymnasium.make does)

The contract, checked when the task is resolved (one line naming what is wrong, before anything runs): the
observation space is a Dict of `point_cloud`, a Box of shape (P, 6) (xyz, rgb in [0, 1]), and `agent_pos`, a Box of
shape (D,); the action space a Box of shape (A,) bounded by [-1, 1]; a step's info holds `success`. An episode
runs env.episode_length policy steps (default: the env's max_episode_steps, else 200); an environment that
terminates earlier holds its last observation and success flag to the end. The episode's success follows
env.success_rule: `any` (success at any step, the default) or `end` (the last step's flag). Clouds are brought to
the points a run asks for in farthest-point order, repeating points where there are fewer (`resample`).
A plugin task has no scripted expert: its demos are a zarr dataset (data.dataset) or the episodes of an expert
callable (data.expert = module:function, observation dict -> action), which data/demos.py rolls out.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from omp_bench.core.errors import UserError
from omp_bench.core.imports import first_line, import_user_module, is_module_name, load_object
from omp_bench.envs.base import Step
from omp_bench.envs.task_spec import DEFAULT_EPISODE_LENGTH, TaskSpec

PREFIX = "gym:"
FAMILY = "gym"
ENTRY_POINT_GROUP = "omp_bench.tasks"
SUCCESS_RULES = ("any", "end")


def is_plugin(name: str) -> bool:
    return name.startswith(PREFIX)


@dataclass(frozen=True)
class GymTaskSpec(TaskSpec):
    """A plugin task: its sizes are read from the environment's spaces when it is resolved."""
    module: str | None = None  # imported before gymnasium.make (gym:<module>:<env id>)
    default_length: int = DEFAULT_EPISODE_LENGTH
    cloud_points: int = 0  # P of the environment's point_cloud
    action_dim: int = 0
    state_dim: int = 0

    @property
    def episode_length(self) -> int:
        return self.default_length

    @property
    def points_stored(self) -> int:
        return self.cloud_points


def parse(name: str) -> tuple[str | None, str]:
    """gym:<module>:<env id> -> (module, env id); gym:<env id> -> (None, env id)."""
    rest = name[len(PREFIX):]
    module, sep, env_id = rest.partition(":")
    if not sep:
        module, env_id = None, rest
    if not env_id or (module is not None and not is_module_name(module)):
        raise UserError(f"task {name!r}: expected gym:<env id> or gym:<module>:<env id>, e.g. "
                        f"gym:mylab.envs:PointMass-v0")
    return module, env_id


def _entry_points() -> list:
    from importlib.metadata import entry_points

    return list(entry_points(group=ENTRY_POINT_GROUP))


def _load(ep) -> None:
    """Import an entry point's module (value `module`), or call its function (`module:function`, no arguments)."""
    what = f"entry point {ep.name!r} ({ep.value}) of group {ENTRY_POINT_GROUP}"
    if not ep.attr:
        import_user_module(ep.module, what)
        return
    register = load_object(f"{ep.module}:{ep.attr}", what, "module or module:function", "mylab.envs:register")
    try:
        if callable(register):
            register()
    except Exception as exc:  # the distribution's own code: one line, its first
        raise UserError(f"{what}: calling {ep.attr} raised {first_line(exc)}") from None


def load_entry_points() -> list[str]:
    """Load every entry point of the `omp_bench.tasks` group; returns their names."""
    eps = _entry_points()
    for ep in eps:
        _load(ep)
    return [ep.name for ep in eps]


def entry_point_tasks() -> dict[str, str]:
    """gym:<env id> -> the entry point that registers it, for `omp-bench list tasks` (gymnasium is imported only
    when some entry point is installed)."""
    eps = _entry_points()
    if not eps:
        return {}
    import gymnasium

    out = {}
    for ep in eps:
        before = set(gymnasium.registry)
        _load(ep)
        out.update({f"{PREFIX}{env_id}": ep.name for env_id in gymnasium.registry if env_id not in before})
    return out


def _registered(name: str, module: str | None, env_id: str) -> None:
    """Make gymnasium know env_id: import the named module, else the entry-point group's modules."""
    import gymnasium

    if module is not None:
        import_user_module(module, f"task {name!r}")  # the working directory importable, as for method plugins
    if env_id not in gymnasium.registry:
        loaded = load_entry_points()
        if env_id not in gymnasium.registry:
            where = f"after importing {module!r}" if module else (
                f"after importing the {ENTRY_POINT_GROUP} entry points: {', '.join(loaded)}" if loaded else
                f"no {ENTRY_POINT_GROUP} entry point is installed")
            raise UserError(f"task {name!r}: gymnasium has no environment {env_id!r} ({where}); name the module "
                            f"that registers it: gym:<module>:{env_id}")


def _make(name: str, module: str | None, env_id: str, **kwargs):
    import gymnasium

    _registered(name, module, env_id)
    try:
        return gymnasium.make(env_id, disable_env_checker=True, **kwargs)
    except Exception as exc:
        raise UserError(f"task {name!r}: gymnasium.make({env_id!r}) failed ({first_line(exc)})") from None


def contract_violation(observation_space, action_space) -> str | None:
    """What the spaces break of the contract (None: nothing)."""
    from gymnasium import spaces

    if not isinstance(observation_space, spaces.Dict):
        return f"its observation space is {type(observation_space).__name__}, not a Dict of point_cloud and agent_pos"
    missing = [k for k in ("point_cloud", "agent_pos") if k not in observation_space.spaces]
    if missing:
        return f"its observation Dict has no {' or '.join(missing)} (it has {', '.join(observation_space.spaces)})"
    cloud, state = observation_space["point_cloud"], observation_space["agent_pos"]
    if not isinstance(cloud, spaces.Box) or len(cloud.shape) != 2 or cloud.shape[1] != 6 or cloud.shape[0] < 1:
        return f"its point_cloud space is {cloud}; expected a Box of shape (points, 6): xyz and rgb"
    if not isinstance(state, spaces.Box) or len(state.shape) != 1 or state.shape[0] < 1:
        return f"its agent_pos space is {state}; expected a Box of shape (state dim,)"
    if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1 or action_space.shape[0] < 1:
        return f"its action space is {action_space}; expected a Box of shape (action dim,) bounded by [-1, 1]"
    if not (np.all(action_space.low == -1.0) and np.all(action_space.high == 1.0)):
        return (f"its action space is bounded by [{np.min(action_space.low):g}, {np.max(action_space.high):g}], "
                f"not [-1, 1]")
    return None


def observation_violation(obs, observation_space, where: str) -> str | None:
    """What an observation from `where` (reset, step) breaks of its own space's keys and shapes (None: nothing)."""
    if not isinstance(obs, dict):
        return f"its {where} returns a {type(obs).__name__} observation, not a dict"
    for key in ("point_cloud", "agent_pos"):
        shape, wanted = np.shape(obs.get(key)), observation_space[key].shape
        if shape != wanted:
            return f"its {where} returns {key} of shape {shape}; its space says {wanted}"
    return None


@lru_cache(maxsize=None)
def spec(name: str) -> GymTaskSpec:
    """Resolve a plugin task: build its environment once, check the contract (spaces, and `success` in the info
    of one step from a reset), and read its sizes."""
    module, env_id = parse(name)
    env = _make(name, module, env_id)
    try:
        problem = contract_violation(env.observation_space, env.action_space)
        if problem is None:
            obs, _ = env.reset(seed=0)
            problem = observation_violation(obs, env.observation_space, "reset")
        if problem is None:
            obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=env.action_space.dtype))
            problem = observation_violation(obs, env.observation_space, "step")
            if problem is None and "success" not in info:
                problem = f"its step info has no 'success' (it has: {', '.join(info) or 'nothing'})"
        if problem:
            raise UserError(f"task {name!r} is not an omp-bench task: {problem}")
        length = env.spec.max_episode_steps if env.spec is not None and env.spec.max_episode_steps else \
            DEFAULT_EPISODE_LENGTH
        return GymTaskSpec(name, FAMILY, env_id, FAMILY, False, module=module, default_length=int(length),
                           cloud_points=int(env.observation_space["point_cloud"].shape[0]),
                           action_dim=int(env.action_space.shape[0]),
                           state_dim=int(env.observation_space["agent_pos"].shape[0]))
    finally:
        env.close()


def source(name: str) -> dict:
    """Where a plugin task's code comes from, for environment.json and the tables' captions: the module of its
    gymnasium entry point and the installed distribution that holds it, with its version (None: on the path)."""
    import gymnasium
    from importlib.metadata import packages_distributions, version

    module, env_id = parse(name)
    _registered(name, module, env_id)
    entry = gymnasium.spec(env_id).entry_point
    where = entry.split(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", str(entry))
    dists = packages_distributions().get(where.split(".")[0], [])
    return {"task": name, "module": where, "distribution": dists[0] if dists else None,
            "version": version(dists[0]) if dists else None}


def resample(cloud: np.ndarray, n_points: int) -> np.ndarray:
    """(P, 6) -> (n_points, 6) float32 in farthest-point order, so that a prefix is itself an FPS (how a stored
    cloud serves train.train_points): FPS down to n_points, or all P points in FPS order, repeated from the first
    until n_points. Repeating, not the built-in tasks' zero rows: PointNet max-pools over the points, so a repeat
    leaves the encoder's feature as it was, and a run stores, trains on and evaluates the same cloud whatever
    point counts its profile sets; a zero row would add a point at the origin where the counts differ."""
    from omp_bench.envs.fps import farthest_point_indices

    cloud = np.asarray(cloud, dtype=np.float32)
    order = farthest_point_indices(cloud[:, :3], min(n_points, len(cloud)), 0)
    return cloud[np.resize(order, n_points)]


class GymTaskEnv:
    """A plugin task's environment as `envs.base.PointCloudEnv`, the interface the evaluator and demo writer use."""

    def __init__(self, task_spec: GymTaskSpec, n_points: int, episode_length: int, success_rule: str | None):
        from omp_bench.envs.pointcloud import CropBox

        rule = success_rule or "any"
        if rule not in SUCCESS_RULES:
            raise UserError(f"env.success_rule={rule!r} is not a rule of plugin tasks; allowed: "
                            f"{', '.join(SUCCESS_RULES)}")
        self.spec = task_spec
        self.n_points, self.episode_length, self.success_rule = n_points, episode_length, rule
        self.action_dim, self.state_dim = task_spec.action_dim, task_spec.state_dim
        self._env = _make(task_spec.name, task_spec.module, task_spec.env_task, max_episode_steps=episode_length)
        box = self._env.observation_space["point_cloud"]
        self.crop = CropBox(tuple(np.min(box.low[:, :3], axis=0)), tuple(np.max(box.high[:, :3], axis=0)))
        self._last_raw: dict | None = None  # the last observation, which an early termination holds
        self._last_success = False
        self._done = False

    def _obs(self, raw: dict) -> dict[str, np.ndarray]:
        return {"point_cloud": resample(raw["point_cloud"], self.n_points),
                "agent_pos": np.asarray(raw["agent_pos"], dtype=np.float32)}

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        raw, _ = self._env.reset(seed=int(seed))
        self._last_raw, self._last_success, self._done = raw, False, False
        return self._obs(raw)

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        """observe=False: no cloud resampled (Step.obs None), for a step whose observation nobody reads."""
        reward = 0.0
        if not self._done:  # after an early termination the episode holds its last observation and flag
            action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
            self._last_raw, reward, terminated, truncated, info = self._env.step(action)
            self._last_success, self._done = bool(info["success"]), bool(terminated or truncated)
        return Step(self._obs(self._last_raw) if observe else None, float(reward), self._last_success)

    def episode_success(self, flags: list[bool]) -> float:
        """'any': success at any step; 'end': the last step's flag."""
        return float(any(flags)) if self.success_rule == "any" else float(bool(flags) and flags[-1])

    def expert_action(self) -> np.ndarray:
        raise UserError(f"task {self.spec.name!r} has no scripted expert; give its demos as --dataset PATH or "
                        f"--set data.expert=module:function")

    def color_frame(self) -> np.ndarray:
        raise UserError(f"task {self.spec.name!r} records no videos (eval.video_episodes must be 0)")

    def close(self) -> None:
        self._env.close()
