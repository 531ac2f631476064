"""Task names (`metaworld-<task>`, `adroit-<task>`, plugin tasks `gym:...`: envs/gym_tasks.py), their families and
difficulty groups, and the env factory."""
from __future__ import annotations

from functools import lru_cache

from omp_bench.core.errors import unknown
from omp_bench.envs.task_spec import TaskSpec

# Seo et al. 2022 difficulty split of all 50 Meta-World tasks; the paper's 34 are marked in PAPER_METAWORLD.
METAWORLD_GROUPS = {
    "easy": ["button-press", "button-press-topdown", "button-press-topdown-wall", "button-press-wall",
             "coffee-button", "dial-turn", "door-close", "door-lock", "door-open", "door-unlock", "drawer-close",
             "drawer-open", "faucet-close", "faucet-open", "handle-press", "handle-press-side", "handle-pull",
             "handle-pull-side", "lever-pull", "plate-slide", "plate-slide-back", "plate-slide-back-side",
             "plate-slide-side", "reach", "reach-wall", "window-close", "window-open", "peg-unplug-side"],
    "medium": ["basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer", "peg-insert-side",
               "push-wall", "soccer", "sweep", "sweep-into"],
    "hard": ["assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"],
    "very-hard": ["shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"],
}
NOT_IN_PAPER = {"button-press-topdown", "button-press-topdown-wall", "coffee-button", "door-lock", "drawer-open",
                "handle-press-side", "handle-pull-side", "basketball", "bin-picking", "box-close", "coffee-push",
                "push-wall", "sweep", "sweep-into", "pick-out-of-hole", "push-back"}
ADROIT_TASKS = ["hammer", "door", "pen"]


@lru_cache(maxsize=1)
def registry() -> dict[str, TaskSpec]:
    out = {}
    for group, names in METAWORLD_GROUPS.items():
        for t in names:
            out[f"metaworld-{t}"] = TaskSpec(f"metaworld-{t}", "metaworld", t, group, t not in NOT_IN_PAPER)
    for t in ADROIT_TASKS:
        out[f"adroit-{t}"] = TaskSpec(f"adroit-{t}", "adroit", t, t, True)
    return out


def family_of(name: str) -> str:
    """The task's family from its name alone (no module imported, no environment built)."""
    from omp_bench.envs import gym_tasks

    return gym_tasks.FAMILY if gym_tasks.is_plugin(name) else name.split("-", 1)[0]


# A plugin task's env id may hold a namespace (gym:ALE/Pong-v5): in folder and file names its "/" is "+", a
# character no task name, module or gymnasium id holds, so the name reads back from the folder.
def folder_name(name: str) -> str:
    return name.replace("/", "+")


def from_folder_name(folder: str) -> str:
    """folder_name's inverse; only a plugin task's name is mapped (a dataset's label may hold a "+" of its own)."""
    from omp_bench.envs import gym_tasks

    return folder.replace("+", "/") if gym_tasks.is_plugin(folder) else folder


def get(name: str) -> TaskSpec:
    """A built-in task, or a plugin task resolved (its environment built once and checked against the contract)."""
    from omp_bench.envs import gym_tasks

    if gym_tasks.is_plugin(name):
        return gym_tasks.spec(name)
    reg = registry()
    if name not in reg:
        raise unknown("task", name, reg)
    return reg[name]


# (action_dim, state_dim) per task, known without building the environment (for profilers and planning).
ADROIT_DIMS = {"hammer": (26, 24), "door": (28, 24), "pen": (24, 24)}
METAWORLD_DIMS = (4, 9)


def dims(name: str) -> tuple[int, int]:
    spec = get(name)
    if spec.family == "gym":
        return spec.action_dim, spec.state_dim
    return METAWORLD_DIMS if spec.family == "metaworld" else ADROIT_DIMS[spec.env_task]


def crop_box(name: str, pc_frame: str = "reference"):
    """A built-in task's crop box (`pointcloud.CropBox`), known without building the environment (its observation
    space's bounds); Meta-World's depends on the cloud frame, Adroit has one frame. A plugin task's is its env's."""
    spec = get(name)
    if spec.family == "gym":
        raise ValueError(f"a plugin task's crop is read from its environment's spaces, not known by name: {name}")
    if spec.family == "metaworld":
        from omp_bench.envs import metaworld

        return metaworld.crop_box(pc_frame or "reference")
    from omp_bench.envs import adroit

    return adroit.crop_box(adroit.VIEWS[spec.env_task])


def make_env(name: str, env_cfg, n_points: int, record: bool = False, color: bool = False, horizon=None):
    """Build the task's environment with the point-cloud observation (`envs.base.PointCloudEnv`).

    `horizon` (a HorizonConfig) tells Meta-World's `reference` success rule which steps the references checked."""
    spec = get(name)
    episode_length = env_cfg.episode_length or spec.episode_length
    if spec.family == "gym":
        from omp_bench.envs.gym_tasks import GymTaskEnv

        return GymTaskEnv(spec, n_points=n_points, episode_length=episode_length, success_rule=env_cfg.success_rule)
    if spec.family == "metaworld":
        from omp_bench.envs.metaworld import MetaWorldEnv

        chunk = {} if horizon is None else {"n_obs_steps": horizon.n_obs_steps,
                                            "n_action_steps": horizon.n_action_steps}
        return MetaWorldEnv(spec.env_task, n_points=n_points, image_size=env_cfg.image_size,
                            episode_length=episode_length, success_rule=env_cfg.success_rule,
                            record=record, color=color, frame=env_cfg.pc_frame, **chunk)
    from omp_bench.envs.adroit import AdroitEnv

    return AdroitEnv(spec.env_task, n_points=n_points, image_size=env_cfg.image_size,
                     episode_length=episode_length, success_rule=env_cfg.success_rule,
                     action_repeat=env_cfg.action_repeat, record=record, color=color)
