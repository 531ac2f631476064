"""A sweep: suite x methods x seeds (x ablation-grid variants) -> runs, each a resolved config and a run folder.

    results/runs/<experiment>/<method>[/<variant>]/<task>/seed<k>/

Planning (this module) knows nothing of processes: `plan` is cheap (no torch, no simulator: see `_template`), so
`--dry-run` of the full paper sweep takes well under two seconds, and `prepare` checks the plan against the
folders on disk. omp_bench.sweep.launcher then hands the runs left to an executor (omp_bench.sweep.executors), one
worker process per run, and tells a callback (the CLI's live view, omp_bench.sweep.progress) what happened:

- a folder whose status is `done` with the same config hash is skipped;
- an unfinished one (stopped, failed, killed) resumes from its latest checkpoint;
- a folder holding a different config is refused and reported, and the sweep goes on without it;
- a failed run records its error in its status.json and does not stop the sweep.

The experiment folder's sweep.json lists every run planned into it (with the refused ones), so `omp-bench status`
knows the runs that have not started yet.
"""
from __future__ import annotations

import copy
import hashlib
import json
import re
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from omp_bench.core import config
from omp_bench.core import preflight, resources, rundir, store
from omp_bench.core.config import RunConfig
from omp_bench.core.errors import UserError, unknown

DEFAULT_RESULTS = rundir.DEFAULT_RESULTS
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=-]*$")  # a folder name that needs no quoting in a shell


# -- ablation grids -------------------------------------------------------------------------------------------
@dataclass
class Grid:
    name: str
    variants: dict[str, dict]  # variant name (its folder) -> config overrides
    methods: list[str] | None = None  # the methods it applies to (None: any)
    description: str = ""


def available_grids() -> list[str]:
    return resources.names("grid")


def load_grid(name: str) -> Grid:
    """An ablation grid by name (suites/ablations/<name>.yaml) or by the path of a YAML file."""
    path = resources.find("grid", name)
    data = config.load_yaml(path)
    extra = set(data) - {"description", "methods", "variants"}
    if extra:
        raise unknown(f"key in grid {path}", sorted(extra)[0], ["description", "methods", "variants"])
    variants = data.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise UserError(f"grid {path} needs a non-empty 'variants' mapping of name -> config overrides")
    for vname, overrides in variants.items():
        if not _SAFE_NAME.match(str(vname)):
            raise UserError(f"grid {path}: variant name {vname!r} is not a plain folder name "
                            f"(letters, digits, . _ + = -; not starting with -)")
        if not isinstance(overrides, dict):
            raise UserError(f"grid {path}: variant {vname!r} must map to config overrides, not {overrides!r}")
    methods = data.get("methods")
    return Grid(path.stem, {str(k): v or {} for k, v in variants.items()}, list(methods) if methods else None,
                str(data.get("description", "")).strip())


def _flat_keys(d: dict, prefix: str = "") -> set[str]:
    """{"objective": {"lambda_da": 0}} -> {"objective.lambda_da"}"""
    out: set[str] = set()
    for k, v in d.items():
        out |= _flat_keys(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}"}
    return out


# -- the plan -------------------------------------------------------------------------------------------------
@dataclass
class SweepSpec:
    methods: list[str]
    seeds: list[int]
    suite: str | None = None
    tasks: list[str] | None = None  # instead of (or restricting) the suite's tasks
    profile: str = "paper"
    grid: str | None = None
    overrides: dict = field(default_factory=dict)  # --set
    results: Path = DEFAULT_RESULTS
    experiment: str | None = None
    evaluate: bool = True  # false: --no-eval (eval.enabled false for every run)
    datasets: list[str] | None = None  # --datasets: zarr datasets without a simulator, each a task (its label)

    def experiment_name(self) -> str:
        if self.experiment:
            return self.experiment
        # a suite, grid or profile may be given as the path of a YAML file: its stem names the experiment
        base = Path(self.suite).stem if self.suite else "datasets" if self.datasets else "tasks"
        return "-".join([base] + ([Path(self.grid).stem] if self.grid else []) +
                        ([Path(self.profile).stem] if self.profile != "paper" else []))


@dataclass
class PlannedRun:
    method: str
    variant: str  # "" without a grid
    task: str
    seed: int
    template: RunConfig  # the resolved config of the method / variant / family, shared by runs: never mutated
    dir: Path
    hash: str

    @property
    def key(self) -> rundir.RunKey:
        return rundir.RunKey(self.method, self.variant, self.task, self.seed)

    @property
    def rel(self) -> str:
        return self.key.rel

    @cached_property
    def cfg(self) -> RunConfig:
        cfg = copy.deepcopy(self.template)
        cfg.task, cfg.seed = self.task, self.seed
        return cfg

    @property
    def epochs(self) -> int:
        return self.template.epochs  # the template has the run's family


def plan(spec: SweepSpec) -> list[PlannedRun]:
    """Every run of the sweep, with its resolved config and folder (nothing is written)."""
    from omp_bench.methods import registry as methods_mod
    from omp_bench.envs import tasks as tasks_mod

    if not spec.methods:
        raise UserError("give at least one method (--methods omp-dde,mp1; omp-bench list methods)")
    if not spec.seeds:
        raise UserError("give at least one seed (--seeds 0,10,20)")
    negative = [s for s in spec.seeds if s < 0]
    if negative:
        raise UserError(f"seed {negative[0]}: seeds must be >= 0")
    for m in spec.methods:
        methods_mod.get(m)
    task_overrides = dataset_tasks(spec) if spec.datasets else {t: {} for t in _tasks_of(spec)}
    task_names = list(task_overrides)
    for t in task_names if not spec.datasets else []:
        tasks_mod.get(t)
    experiment = spec.experiment_name()
    if not _SAFE_NAME.match(experiment):
        raise UserError(f"experiment name {experiment!r} is not a plain folder name (letters, digits, . _ + = -)")
    grid = load_grid(spec.grid) if spec.grid else None
    variants = grid.variants if grid else {"": {}}
    if grid:
        if grid.methods and not set(spec.methods) <= set(grid.methods):
            bad = sorted(set(spec.methods) - set(grid.methods))[0]
            raise UserError(f"grid {grid.name!r} does not apply to method {bad!r}; it applies to: "
                            f"{', '.join(grid.methods)}")
        clash = _flat_keys(spec.overrides) & set().union(*(_flat_keys(v) for v in variants.values()))
        if clash:
            raise UserError(f"--set {sorted(clash)[0]} clashes with grid {grid.name!r}, which sets it per variant")
    root = preflight.folder_path(Path(spec.results) / experiment, "--results")
    seeds = list(dict.fromkeys(int(s) for s in spec.seeds))  # a repeated seed or method is one run, not two
    runs = []
    common = spec.overrides if spec.evaluate else config.deep_update(spec.overrides, {"eval": {"enabled": False}})
    for method in dict.fromkeys(spec.methods):
        for vname, vover in variants.items():
            overrides = config.deep_update(common, vover)
            for task in task_names:
                try:
                    template, as_dict = _template(method, task, spec.profile,
                                                  config.deep_update(overrides, task_overrides[task]),
                                                  label=bool(spec.datasets))
                except UserError as exc:
                    if not vname:
                        raise
                    raise UserError("\n".join(f"grid {grid.name!r} variant {vname!r}: {line}"
                                               for line in str(exc).splitlines())) from None
                for seed in seeds:
                    run_dir = rundir.RunKey(method, vname, task, seed).path(root)
                    h = config.hash_of({**as_dict, "task": task, "seed": seed})
                    runs.append(PlannedRun(method, vname, task, seed, template, run_dir, h))
    return runs


def check_inputs(runs: list[PlannedRun], local: bool) -> None:
    """At planning: every dataset the runs are given (data.dataset) is valid, and, when they run here (`local`),
    the device each asks for exists on this machine (a CUDA device where there is none is refused). Torch is
    imported only when a run asks for a device other than cpu or auto."""
    for path, points, task, channels in sorted({(r.template.data.dataset, r.template.train.train_points,
                                                 None if r.cfg.without_simulator else r.task,
                                                 r.template.network.pc_channels)
                                                for r in runs if r.template.data.dataset}, key=str):
        preflight.dataset(Path(path).expanduser(), points, task, channels)
    for device in sorted({r.template.train.device for r in runs} - {"cpu", "auto"}) if local else []:
        preflight.device(device, "train.device")


def dataset_label(path: Path | str) -> str:
    """The task name of a dataset without a simulator: its file name without the extension (robot.zarr: robot)."""
    return Path(str(path).rstrip("/")).stem


def dataset_tasks(spec: SweepSpec) -> dict[str, dict]:
    """--datasets: label -> the overrides of its runs (data.dataset). They go with --no-eval alone: a dataset has
    no simulator to evaluate in, and a suite or --tasks would name simulator tasks beside them."""
    if spec.suite is not None or spec.tasks:
        raise UserError("give --datasets or --suite/--tasks, not both (a dataset is a task of its own)")
    if spec.evaluate:
        raise UserError("--datasets needs --no-eval: a dataset without a simulator has nothing to evaluate in")
    out: dict[str, dict] = {}
    for path in spec.datasets:
        label = dataset_label(path)
        if label in out:
            raise UserError(f"datasets {out[label]['data']['dataset']} and {path} would both be task {label!r} "
                            f"(each is named after its file); rename one")
        out[label] = {"data": {"dataset": str(path)}}
    return out


def _tasks_of(spec: SweepSpec) -> list[str]:
    if spec.suite is None and not spec.tasks:
        raise UserError("give --suite NAME or --tasks t1,t2 (omp-bench list tasks)")
    if spec.suite is None:
        return list(dict.fromkeys(spec.tasks))
    from omp_bench.sweep.suites import load_suite

    suite_tasks = list(load_suite(spec.suite).tasks)
    if spec.tasks:
        outside = [t for t in spec.tasks if t not in suite_tasks]
        if outside:
            raise UserError(f"task {outside[0]!r} is not in suite {spec.suite!r}; its tasks: {', '.join(suite_tasks)}")
        return [t for t in suite_tasks if t in spec.tasks]
    return suite_tasks


# A resolved config depends on the method, the task's family and reference defaults (pen's episode), the profile and
# the overrides; the seed and the task name are only copied in. Resolving validates the objective settings, which
# imports the objective modules and so torch (about 1.5 s). The resolved template is therefore kept in the cache,
# keyed by those inputs and by a fingerprint of the code and profile files, so planning the paper sweep imports
# neither torch nor a simulator.
_TEMPLATES: dict[str, tuple[RunConfig, dict]] = {}


def _template(method: str, task: str, profile: str, overrides: dict, label: bool = False) -> tuple[RunConfig, dict]:
    """The resolved config for (method, the task's family and defaults, profile, overrides), and its to_dict().
    `label`: the task names a dataset without a simulator (its overrides name the dataset)."""
    from omp_bench.envs import tasks as tasks_mod
    from omp_bench.methods import registry as methods_mod

    spec = None if label else tasks_mod.get(task)
    task_class = [spec.family, spec.episode_length, spec.points_stored] if spec else ["dataset"]  # pen's own too
    fingerprint = _code_fingerprint()
    key_blob = json.dumps([method, task_class, profile, _profile_stamp(profile), overrides], sort_keys=True,
                          default=str)
    key = f"{fingerprint[:12]}-{hashlib.sha256(key_blob.encode()).hexdigest()[:16]}"
    if key not in _TEMPLATES and not methods_mod.is_built_in(method):
        # a plugin's code is outside the fingerprint, and its contract check imported it (and torch) already
        cfg = config.resolve(method, task, 0, profile, overrides)
        _TEMPLATES[key] = (cfg, cfg.to_dict())
    if key not in _TEMPLATES:
        folder = store.cache_dir("plans")
        path = folder / f"{key}.json"
        cfg = None
        if path.exists():
            try:
                cfg = config.from_dict(json.loads(path.read_text()))
            except (ValueError, UserError, TypeError):
                cfg = None  # an unreadable memo is recomputed
        if cfg is None:
            cfg = config.resolve(method, task, 0, profile, overrides)
            for stale in folder.glob("*.json"):  # memos of older code are never read again
                if not stale.name.startswith(fingerprint[:12]):
                    stale.unlink(missing_ok=True)
            store.atomic_write_json(path, cfg.to_dict())
        _TEMPLATES[key] = (cfg, cfg.to_dict())
    return _TEMPLATES[key]


def _profile_stamp(profile: str) -> list | None:
    """A profile given as a path is outside the fingerprinted folders: its own modification time and size."""
    if not resources.is_path(profile):
        return None
    stat = resources.find("profile", profile).stat()
    return [stat.st_mtime_ns, stat.st_size]


_FINGERPRINT: list[str] = []


def _code_fingerprint() -> str:
    if not _FINGERPRINT:
        profiles = [(str(p), p) for folder in resources.folders("profile") if folder.is_dir()
                    for p in sorted(folder.iterdir()) if p.suffix in resources.YAML_SUFFIXES]
        stats = [(name, p.stat().st_mtime_ns, p.stat().st_size) for name, p in [*resources.code_files(), *profiles]]
        _FINGERPRINT.append(hashlib.sha256(json.dumps(stats).encode()).hexdigest())
    return _FINGERPRINT[0]


# -- what to do with each run ---------------------------------------------------------------------------------
def action_of(run: PlannedRun) -> tuple[str, str | None]:
    """run (a fresh folder) | resume | skip (done) | conflict (the folder holds another config), with a message."""
    try:
        conflict = rundir.different_config(run.dir, run.hash, "use another --experiment or remove the folder")
    except UserError as exc:
        return "conflict", str(exc)
    if conflict:
        return "conflict", conflict
    if not rundir.is_run_dir(run.dir):
        return "run", None
    if rundir.read_status(run.dir).get("state") == "done":
        return "skip", None
    return ("resume" if rundir.checkpoint_file(run.dir, "last").exists() else "run"), None


def write_config(run: PlannedRun) -> None:
    """The run's config.yaml (the worker's train_run re-checks it)."""
    rundir.write_config(run.dir, run.hash, run.cfg.to_dict())


def write_ledger(exp_dir: Path, runs: list[PlannedRun], conflicts: dict[str, str], spec: SweepSpec) -> None:
    """Add this invocation's runs to the experiment's sweep.json."""
    entries = {r.rel: {"method": r.method, "variant": r.variant, "task": r.task, "seed": r.seed,
                       "config_hash": r.hash, "epochs": r.epochs, "conflict": conflicts.get(r.rel)} for r in runs}
    invocation = {"time": time.time(), "suite": spec.suite, "tasks": spec.tasks, "methods": spec.methods,
                  "seeds": spec.seeds, "profile": spec.profile, "grid": spec.grid, "overrides": spec.overrides,
                  **({"datasets": spec.datasets} if spec.datasets else {}),
                  **({} if spec.evaluate else {"evaluate": False})}
    rundir.add_to_ledger(exp_dir, entries, invocation)


@dataclass
class Prepared:
    """A plan checked against the folders on disk: what is left to run, what is done, what is refused."""
    todo: list[PlannedRun]
    skipped: int
    conflicts: dict[str, str]  # rel -> why the folder is refused


def prepare_datasets(runs: list[PlannedRun], console=None) -> list[Path]:
    """Every dataset the runs need, made (in parallel, here) or checked once before a cluster sweep submits: its
    jobs then only read them, instead of racing to generate the same demos behind a shared-filesystem lock."""
    from omp_bench.data import demos
    from omp_bench.data.zarr_io import read_dataset

    given = sorted({str(r.cfg.data.dataset) for r in runs if r.cfg.data.dataset})
    for path in given:
        read_dataset(Path(path).expanduser())  # a one-line error now, not one per job later
    settings = list({s.key(): s for s in (demos.DemoSettings.from_run(r.cfg) for r in runs
                                           if not r.cfg.data.dataset)}.values())
    missing = [s for s in settings if not s.path().exists()]
    if console is not None:
        console.print(f"datasets: {len(settings) + len(given)} needed, {len(missing)} to make before submitting",
                      highlight=False)
    return demos.ensure_many(settings, show_progress=console is not None and console.is_terminal)


def prepare(runs: list[PlannedRun], spec: SweepSpec) -> Prepared:
    """Record the plan in the experiment's ledger and write the config.yaml of every run left to do."""
    todo, skipped, conflicts = [], 0, {}
    for run in runs:
        action, message = action_of(run)
        if action == "conflict":
            conflicts[run.rel] = message
        elif action == "skip":
            skipped += 1
        else:
            todo.append(run)
    exp_dir = Path(spec.results) / spec.experiment_name()
    exp_dir.mkdir(parents=True, exist_ok=True)
    write_ledger(exp_dir, runs, conflicts, spec)
    for run in todo:
        write_config(run)
    return Prepared(todo, skipped, conflicts)
