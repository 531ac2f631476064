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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omp_bench.envs import tasks
from omp_bench.core import preflight
from omp_bench.core.errors import UserError
from omp_bench.core.store import cache_dir, file_lock, replacing_dir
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

    fn = load_function(ref, f"data.expert={ref!r}")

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


class Recorder:
    """The recording environment and the expert that roll out the episodes of these settings."""

    def __init__(self, settings: DemoSettings):
        from omp_bench.core.config import EnvConfig

        env_cfg = EnvConfig(episode_length=settings.episode_length, image_size=settings.image_size,
                            action_repeat=settings.action_repeat, pc_frame=settings.pc_frame)
        self.min_success = settings.min_success_steps or FAMILY_MIN_SUCCESS[tasks.get(settings.task).family]
        self.env = tasks.make_env(settings.task, env_cfg, n_points=settings.points, record=True, color=True)
        try:
            self.expert = None if settings.expert is None else load_expert(settings.expert, self.env.action_dim)
        except BaseException:
            self.env.close()
            raise

    def episode(self, seed: int) -> dict[str, np.ndarray] | None:
        return collect_episode(self.env, seed, self.min_success, self.expert)

    def close(self) -> None:
        self.env.close()


class Acceptance:
    """Which seeds make a dataset: seeds settings.seed, +1, ... are judged in seed order and the first
    `settings.episodes` that pass the success filter are kept. Episodes may arrive in any order (parallel
    workers); judging waits for the next seed's, so the dataset does not depend on the order of completion."""

    def __init__(self, settings: DemoSettings):
        self.settings = settings
        self.wanted = settings.episodes
        self.next_to_issue = self.next_to_judge = settings.seed
        self.arrived: dict[int, dict | None] = {}
        self.episodes: list[dict[str, np.ndarray]] = []
        self.seeds: list[int] = []
        self.rejected: list[int] = []

    @property
    def done(self) -> bool:
        return len(self.seeds) >= self.wanted  # seeds, not episodes: a stored dataset's episodes are dropped

    def wants_more(self) -> bool:
        """Whether another seed is worth rolling out now: the accepted ones plus every issued seed not yet judged
        (counted as if it will pass) fall short of the episodes wanted."""
        return not self.done and len(self.seeds) + (self.next_to_issue - self.next_to_judge) < self.wanted

    def issue(self) -> int:
        self.next_to_issue += 1
        return self.next_to_issue - 1

    def add(self, seed: int, episode: dict[str, np.ndarray] | None) -> int:
        """An episode (None: it failed the filter) rolled out from `seed`; judges every seed now in order.
        Returns how many episodes that accepted."""
        before = len(self.seeds)
        self.arrived[seed] = episode
        while self.next_to_judge in self.arrived and not self.done:
            if len(self.rejected) > MAX_ATTEMPTS_FACTOR * self.wanted:
                raise UserError(f"{self.settings.task}: the expert passed the success filter in only "
                                f"{len(self.episodes)} of {len(self.episodes) + len(self.rejected)} episodes; "
                                f"wanted {self.wanted}")
            seed = self.next_to_judge
            ep = self.arrived.pop(seed)
            (self.episodes.append(ep), self.seeds.append(seed)) if ep is not None else self.rejected.append(seed)
            self.next_to_judge += 1
        if self.done:
            self.arrived.clear()  # later seeds rolled out speculatively are not needed
        return len(self.seeds) - before


def roll_out_serially(accept: Acceptance, on_episode=None) -> None:
    """Every episode of one dataset in this process, in one environment. on_episode(accept, n): n more accepted."""
    recorder = Recorder(accept.settings)
    try:
        while not accept.done:
            seed = accept.issue()
            accepted = accept.add(seed, recorder.episode(seed))
            if accepted and on_episode:
                on_episode(accept, accepted)
    finally:
        recorder.close()


def write(accept: Acceptance, out: Path) -> dict:
    """The accepted episodes as a dataset at `out`, with the seeds that made it in its attributes."""
    episodes = accept.episodes
    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    ends = np.cumsum([len(e["action"]) for e in episodes]).astype(np.int64)
    write_dataset(out, arrays, ends)
    info = {"settings": accept.settings.__dict__, "episode_seeds": accept.seeds, "rejected_seeds": accept.rejected,
            "generated_by_pid": os.getpid()}
    import zarr

    root = zarr.open_group(str(out), mode="a", zarr_format=2)
    root.attrs["omp_bench"] = info
    return info


def generate(settings: DemoSettings, out: Path, progress=None, workers: int = 1) -> dict:
    """Roll out the expert until `settings.episodes` episodes pass the filter, then write the dataset at `out`, a
    new path (refused before any episode if something is there; written beside it and renamed into place).
    workers > 1: the episodes in that many processes (data/demo_pool.py); the dataset is the same."""
    out = preflight.new_folder_path(Path(out).expanduser(), "dataset")
    accept = Acceptance(settings)
    on_episode = _progress_callback(progress)
    if workers > 1:
        from omp_bench.data import demo_pool

        demo_pool.roll_out([accept], workers, Recorder, on_episode=on_episode)
    else:
        roll_out_serially(accept, on_episode)
    with replacing_dir(out, overwrite=False) as tmp:
        return write(accept, tmp)


def _progress_callback(progress):
    """progress(accepted, wanted) as an on_episode(accept, n) callback."""
    return progress and (lambda accept, _: progress(len(accept.seeds), accept.wanted))


# Set in cluster jobs (Slurm, Ray): their sweep made every dataset before submitting, so a job only reads one.
# Hundreds of jobs racing to generate the same demos behind a file lock on a shared filesystem, where locks
# are unreliable, is what this avoids.
READ_ONLY_ENV = "OMP_BENCH_DEMOS_READ_ONLY"


def ensure(settings: DemoSettings, progress=None, workers: int | None = None) -> Path:
    """The cached dataset for these settings, generated once, its episodes on `workers` processes (default: the
    cores this process was given, core/cores.py). Concurrent callers wait on a lock; the dataset is written into a
    temporary folder and renamed into place, so a reader never sees a half-written one."""
    return _make([settings], workers, _progress_callback(progress))[0]


def dataset_for_run(cfg, progress=None) -> Path:
    """--dataset PATH if given (validated), else the cached expert demos for the run's settings."""
    if cfg.data.dataset:
        path = Path(cfg.data.dataset).expanduser()
        read_dataset(path)  # fails early with a one-line error if missing or corrupt
        return path
    return ensure(DemoSettings.from_run(cfg), progress)


def _check_writable(final: Path) -> None:
    if os.environ.get(READ_ONLY_ENV) == "1":
        raise UserError(f"demo dataset {final} is missing; a cluster job only reads the demos its sweep made "
                        f"before submitting (rerun the sweep command: it makes them first)")


def _store(accept: Acceptance) -> None:
    """Write one finished dataset into the cache: a temporary folder renamed into place. Its episodes are then
    dropped (a sweep's datasets do not all fit in memory at once)."""
    with replacing_dir(accept.settings.path()) as tmp:
        write(accept, tmp)
    accept.episodes.clear()


def _make(settings: list[DemoSettings], workers: int | None, on_episode=None) -> list[Path]:
    """The cached datasets for `settings`, the missing ones generated: every episode of every missing dataset on
    one pool of `workers` processes (1: here, serially). Each missing dataset's lock is held meanwhile (taken in
    path order, so two callers asking for overlapping sets cannot deadlock)."""
    from contextlib import ExitStack

    from omp_bench.core import cores

    todo = list({s.path(): s for s in settings if not s.path().exists()}.values())
    for s in todo:
        _check_writable(s.path())
    with ExitStack() as locks:
        for s in sorted(todo, key=lambda s: str(s.path())):
            locks.enter_context(file_lock(s.path().with_suffix(".lock")))
        accepts = [Acceptance(s) for s in todo if not s.path().exists()]  # made by another caller meanwhile
        workers = workers or cores.given()
        if accepts and workers > 1:
            from omp_bench.data import demo_pool

            demo_pool.roll_out(accepts, workers, Recorder, on_done=_store, on_episode=on_episode)
        for accept in accepts if workers <= 1 else ():
            roll_out_serially(accept, on_episode)
            _store(accept)
    return [s.path() for s in settings]


def ensure_many(settings: list[DemoSettings], workers: int | None = None, show_progress: bool = True) -> list[Path]:
    """Datasets for several tasks (cached ones are returned at once), the missing ones' episodes on `workers`
    parallel processes (default: the cores this process was given)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    missing = [s for s in settings if not s.path().exists()]
    with Progress(TextColumn("expert demos"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[last]}"),
                  TimeElapsedColumn(), disable=not (show_progress and missing)) as progress:
        bar = progress.add_task("episodes", total=sum(s.episodes for s in missing), last="")
        return _make(settings, workers, lambda accept, n: progress.update(bar, advance=n, last=accept.settings.task))
