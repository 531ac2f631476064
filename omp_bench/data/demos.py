"""Expert demonstrations -> a cached zarr dataset in the reference layout, generated once per task and settings.

An episode is the expert acting for `episode_length` steps from a seeded reset; it is kept when it has at least
`min_success_steps` success steps (Meta-World 5, Adroit 10: the references' filters). Seeds run demo_seed,
demo_seed + 1, ... until enough episodes are accepted, and every accepted seed is stored in meta/episode_seeds,
so the same settings give byte-identical datasets. The expert is the task's scripted one, or the function that
data.expert names (module:function, observation dict -> action: how a plugin task gets its demos).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omp_bench.envs import tasks
from omp_bench.core.errors import UserError
from omp_bench.core.store import cache_dir, file_lock, replace_dir
from omp_bench.data.zarr_io import read_dataset, write_dataset

FAMILY_MIN_SUCCESS = {"metaworld": 5, "adroit": 10, "gym": 1}  # plugin tasks: at least one success step
MAX_ATTEMPTS_FACTOR = 5  # give up after this many rejected episodes per wanted episode


@dataclass(frozen=True)
class DemoSettings:
    task: str
    episodes: int = 10
    points: int = 1024
    episode_length: int = 200
    image_size: int | None = None
    min_success_steps: int | None = None
    action_repeat: int | None = None
    seed: int = 0
    pc_frame: str = "reference"
    expert: str | None = None  # module:function; None: the task's scripted expert

    @classmethod
    def from_run(cls, cfg) -> "DemoSettings":
        return cls(task=cfg.task, episodes=cfg.data.demos, points=cfg.data.points_stored,
                   episode_length=cfg.env.episode_length, image_size=cfg.env.image_size,
                   min_success_steps=cfg.data.min_success_steps, action_repeat=cfg.env.action_repeat,
                   seed=cfg.data.demo_seed, pc_frame=cfg.env.pc_frame, expert=cfg.data.expert)

    def key(self) -> str:
        """The settings' hash; a setting added later is left out at its earlier value (the scripted expert), so
        the datasets cached before it keep their names."""
        kept = {k: v for k, v in self.__dict__.items() if not (k == "expert" and v is None)}
        blob = json.dumps(kept, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:10]

    def path(self) -> Path:
        return cache_dir("demos") / f"{tasks.folder_name(self.task)}-{self.episodes}ep-{self.key()}.zarr"


def load_expert(ref: str, action_dim: int):
    """The function data.expert names, wrapped so that what it returns is checked: (action_dim,) finite numbers."""
    from omp_bench.core.imports import load_function

    fn = load_function(ref, "data.expert")

    def act(obs: dict) -> np.ndarray:
        action = np.asarray(fn(obs), dtype=np.float32)
        wrong = f"an action of shape {action.shape}" if action.shape != (action_dim,) else \
            "NaN or inf" if not np.isfinite(action).all() else None
        if wrong:
            raise UserError(f"data.expert={ref!r} returned {wrong}; the task takes finite actions of shape "
                            f"({action_dim},)")
        return action

    return act


def collect_episode(env, seed: int, min_success: int, expert=None) -> dict[str, np.ndarray] | None:
    """One expert rollout (`expert(obs)`, else the env's scripted expert); None if it fails the success filter."""
    obs = env.reset(seed)
    rows: dict[str, list] = {k: [] for k in ("point_cloud", "state", "action", "img", "depth", "full_state")}
    successes = 0
    for _ in range(env.episode_length):
        action = env.expert_action() if expert is None else expert(obs)
        for key, src in (("point_cloud", "point_cloud"), ("state", "agent_pos"), ("img", "img"),
                         ("depth", "depth"), ("full_state", "full_state")):
            if src in obs:
                rows[key].append(obs[src])
        rows["action"].append(action)
        step = env.step(action)
        obs = step.obs
        successes += step.success
    if successes < min_success:
        return None
    return {k: np.stack(v) for k, v in rows.items() if v}


def generate(settings: DemoSettings, out: Path, progress=None) -> dict:
    """Roll out the expert until `settings.episodes` episodes pass the filter, then write the dataset at `out`."""
    from omp_bench.core.config import EnvConfig

    spec = tasks.get(settings.task)
    min_success = settings.min_success_steps or FAMILY_MIN_SUCCESS[spec.family]
    env_cfg = EnvConfig(episode_length=settings.episode_length, image_size=settings.image_size,
                        action_repeat=settings.action_repeat, pc_frame=settings.pc_frame)
    env = tasks.make_env(settings.task, env_cfg, n_points=settings.points, record=True, color=True)
    expert = None if settings.expert is None else load_expert(settings.expert, env.action_dim)
    episodes, seeds, rejected = [], [], []
    seed = settings.seed
    try:
        while len(episodes) < settings.episodes:
            if len(rejected) > MAX_ATTEMPTS_FACTOR * settings.episodes:
                raise UserError(f"{settings.task}: the expert passed the success filter in only {len(episodes)} of "
                                f"{len(episodes) + len(rejected)} episodes; wanted {settings.episodes}")
            ep = collect_episode(env, seed, min_success, expert)
            (episodes.append(ep), seeds.append(seed)) if ep is not None else rejected.append(seed)
            seed += 1
            if progress:
                progress(len(episodes), settings.episodes)
    finally:
        env.close()
    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    ends = np.cumsum([len(e["action"]) for e in episodes]).astype(np.int64)
    write_dataset(out, arrays, ends)
    info = {"settings": settings.__dict__, "episode_seeds": seeds, "rejected_seeds": rejected,
            "generated_by_pid": os.getpid()}
    import zarr

    root = zarr.open_group(str(out), mode="a", zarr_format=2)
    root.attrs["omp_bench"] = info
    return info


# Set in cluster jobs (Slurm, Ray): their sweep made every dataset before submitting, so a job only reads one.
# Hundreds of jobs racing to generate the same demos behind a file lock on a shared filesystem, where locks
# are unreliable, is what this avoids.
READ_ONLY_ENV = "OMP_BENCH_DEMOS_READ_ONLY"


def ensure(settings: DemoSettings, progress=None) -> Path:
    """The cached dataset for these settings, generated once. Concurrent callers wait on a lock; the dataset is
    written into a temporary folder and renamed into place, so a reader never sees a half-written one."""
    final = settings.path()
    if final.exists():
        return final
    if os.environ.get(READ_ONLY_ENV) == "1":
        raise UserError(f"demo dataset {final} is missing; a cluster job only reads the demos its sweep made "
                        f"before submitting (rerun the sweep command: it makes them first)")
    with file_lock(final.with_suffix(".lock")):
        if final.exists():
            return final
        tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            generate(settings, tmp, progress)
            replace_dir(tmp, final)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def dataset_for_run(cfg, progress=None) -> Path:
    """--dataset PATH if given (validated), else the cached expert demos for the run's settings."""
    if cfg.data.dataset:
        path = Path(cfg.data.dataset).expanduser()
        read_dataset(path)  # fails early with a one-line error if missing or corrupt
        return path
    return ensure(DemoSettings.from_run(cfg), progress)


def _ensure_in_worker(settings: DemoSettings) -> str:
    import torch

    torch.set_num_threads(1)  # one core per worker: oversubscribed threads were measured 10x slower
    return str(ensure(settings))


def ensure_many(settings: list[DemoSettings], workers: int = 2, show_progress: bool = True) -> list[Path]:
    """Datasets for several tasks, generated in parallel processes (cached ones are returned at once)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    todo = [s for s in settings if not s.path().exists()]
    if todo:
        with Progress(TextColumn("expert demos"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[last]}"),
                      TimeElapsedColumn(), disable=not show_progress) as progress:
            bar = progress.add_task("demos", total=len(todo), last="")
            # spawn, not fork: a forked child of a process that already holds torch/OpenMP threads or an EGL
            # context can deadlock (seen with the test runner after rendering tests)
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx) as pool:
                futures = {pool.submit(_ensure_in_worker, s): s for s in todo}
                for fut in as_completed(futures):
                    fut.result()  # re-raises a worker's UserError in this process
                    progress.update(bar, advance=1, last=futures[fut].task)
    return [s.path() for s in settings]
