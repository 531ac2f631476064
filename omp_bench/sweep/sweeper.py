"""A sweep: suite x methods x seeds (x ablation-grid variants) -> runs, each a resolved config and a run folder.

    results/runs/<experiment>/<method>[/<variant>]/<task>/seed<k>/

`plan` is cheap (no torch, no simulator: see `_template`), so `--dry-run` of the full paper sweep takes well under
two seconds. `execute` hands the runs to an executor (omp_bench.executors), one worker process per run:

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
import signal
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

    def experiment_name(self) -> str:
        if self.experiment:
            return self.experiment
        # a suite, grid or profile may be given as the path of a YAML file: its stem names the experiment
        base = Path(self.suite).stem if self.suite else "tasks"
        return "-".join([base] + ([Path(self.grid).stem] if self.grid else []) +
                        ([Path(self.profile).stem] if self.profile != "paper" else []))


@dataclass
class Run:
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


def plan(spec: SweepSpec) -> list[Run]:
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
    task_names = _tasks_of(spec)
    for t in task_names:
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
    for method in dict.fromkeys(spec.methods):
        for vname, vover in variants.items():
            overrides = config.deep_update(spec.overrides, vover)
            for task in task_names:
                template, as_dict = _template(method, task, spec.profile, overrides)
                for seed in seeds:
                    run_dir = rundir.RunKey(method, vname, task, seed).path(root)
                    h = config.hash_of({**as_dict, "task": task, "seed": seed})
                    runs.append(Run(method, vname, task, seed, template, run_dir, h))
    return runs


def check_devices(runs: list[Run]) -> None:
    """The device every run asks for exists on this machine (a CUDA device is refused at planning where there is
    none); torch is imported only when a run asks for something other than cpu or auto."""
    for device in sorted({r.template.train.device for r in runs} - {"cpu", "auto"}):
        preflight.device(device, "train.device")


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


# A resolved config depends on the method, the task's family, the profile and the overrides; the seed and the
# task name are only copied in. Resolving validates the objective settings, which imports the objective modules
# and so torch (about 1.5 s). The resolved template is therefore kept in the cache, keyed by those inputs and by
# a fingerprint of the code and profile files, so planning the paper sweep imports neither torch nor a simulator.
_TEMPLATES: dict[str, tuple[RunConfig, dict]] = {}


def _template(method: str, task: str, profile: str, overrides: dict) -> tuple[RunConfig, dict]:
    """The resolved config for (method, the task's family, profile, overrides), and its to_dict()."""
    family = task.split("-", 1)[0]
    fingerprint = _code_fingerprint()
    key_blob = json.dumps([method, family, profile, _profile_stamp(profile), overrides], sort_keys=True, default=str)
    key = f"{fingerprint[:12]}-{hashlib.sha256(key_blob.encode()).hexdigest()[:16]}"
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
def action_of(run: Run) -> tuple[str, str | None]:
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


def write_config(run: Run) -> None:
    """The run's config.yaml (the worker's train.run re-checks it)."""
    rundir.write_config(run.dir, run.hash, run.cfg.to_dict())


def write_ledger(exp_dir: Path, runs: list[Run], conflicts: dict[str, str], spec: SweepSpec) -> None:
    """Add this invocation's runs to the experiment's sweep.json."""
    entries = {r.rel: {"method": r.method, "variant": r.variant, "task": r.task, "seed": r.seed,
                       "config_hash": r.hash, "epochs": r.epochs, "conflict": conflicts.get(r.rel)} for r in runs}
    invocation = {"time": time.time(), "suite": spec.suite, "tasks": spec.tasks, "methods": spec.methods,
                  "seeds": spec.seeds, "profile": spec.profile, "grid": spec.grid, "overrides": spec.overrides}
    rundir.add_to_ledger(exp_dir, entries, invocation)


# -- execution ------------------------------------------------------------------------------------------------
@dataclass
class Summary:
    experiment: str
    planned: int
    skipped: int = 0
    states: dict[str, str] = field(default_factory=dict)  # rel -> final state of the runs executed now
    errors: dict[str, str] = field(default_factory=dict)  # rel -> error (failed and refused runs)
    conflicts: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def count(self, state: str) -> int:
        return sum(1 for s in self.states.values() if s == state)

    @property
    def ok(self) -> bool:
        return not self.conflicts and all(s == "done" for s in self.states.values())


def describe_exit(code: int | None) -> str:
    if code is None:
        return "the job ended without a result (its node or process died)"
    if code < 0:
        return f"worker killed by {signal.Signals(-code).name}"
    return f"worker exited with code {code}"


def _finish(run: Run, code: int | None, stopping: bool = False) -> str:
    """A run's final state once its worker ended. A worker that died without saying (kill -9, out of memory) is
    recorded here: as failed, or as stopped when the sweep itself was stopping it."""
    from omp_bench.run.worker import EXIT_BUSY

    if code == EXIT_BUSY:
        return "busy"
    status = rundir.read_status(run.dir)
    if status.get("state") in ("done", "failed", "stopped"):
        return status["state"]
    state = "stopped" if stopping else "failed"
    rundir.write_status(run.dir, state=state, error=describe_exit(code), finished=time.time())
    return state


def prepare_datasets(runs: list[Run], console=None) -> list[Path]:
    """Every dataset the runs need, made (in parallel, here) or checked once before a cluster sweep submits: its
    jobs then only read them, instead of racing to generate the same demos behind a shared-filesystem lock."""
    import os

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
    return demos.ensure_many(settings, workers=min(len(missing) or 1, os.cpu_count() or 1),
                             show_progress=console is not None and console.is_terminal)


def execute(runs: list[Run], spec: SweepSpec, executor, console=None, wait: bool = True) -> Summary:
    """Run what is left of the plan on `executor`, showing live progress; returns what happened.
    On KeyboardInterrupt the started runs are stopped (they record `stopped` and resume on the next call)."""
    from omp_bench.sweep.progress import LiveProgress

    t0 = time.time()
    experiment = spec.experiment_name()
    exp_dir = Path(spec.results) / experiment
    summary = Summary(experiment, len(runs))
    todo: list[Run] = []
    for run in runs:
        action, message = action_of(run)
        if action == "conflict":
            summary.conflicts[run.rel] = message
        elif action == "skip":
            summary.skipped += 1
        else:
            todo.append(run)
    exp_dir.mkdir(parents=True, exist_ok=True)
    write_ledger(exp_dir, runs, summary.conflicts, spec)
    for run in todo:
        write_config(run)
    by_dir = {run.dir: run for run in todo}
    progress = LiveProgress(experiment, {r.dir: (r.rel, r.epochs) for r in runs}, {r.dir for r in todo}, console,
                            {r.dir: summary.conflicts[r.rel] for r in runs if r.rel in summary.conflicts})
    started: set[Path] = set()
    if todo and getattr(executor, "prepares_datasets", False):
        prepare_datasets(todo, console)
    try:
        executor.submit([r.dir for r in todo])
        if not wait:
            return summary
        pending = set(by_dir)
        with progress:
            while pending:
                ended = executor.poll()
                started |= executor.active()
                for run_dir, code in ended:
                    summary.states[by_dir[run_dir].rel] = _finish(by_dir[run_dir], code)
                    pending.discard(run_dir)
                progress.update(executor.active(), [d for d, _ in ended])
                if pending:
                    time.sleep(executor.poll_interval)
    except KeyboardInterrupt:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not orphan the workers
        try:
            executor.stop()
        finally:
            signal.signal(signal.SIGINT, previous)
        for run_dir in started:
            if by_dir[run_dir].rel not in summary.states:
                summary.states[by_dir[run_dir].rel] = _finish(by_dir[run_dir], None, stopping=True)
        raise
    finally:
        executor.close()
    for run in todo:
        if summary.states.get(run.rel) != "done":
            summary.errors[run.rel] = rundir.read_status(run.dir).get("error") or summary.states.get(run.rel, "")
    summary.seconds = time.time() - t0
    return summary
