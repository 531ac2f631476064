"""The run folder's on-disk contract: every name in a run folder, and the one reader and writer of each.

    <results>/<experiment>/sweep.json                     the ledger: every run planned into the experiment
    <results>/<experiment>/<method>[/<variant>]/<task>/seed<k>/
        config.yaml          {"config_hash": ..., "config": RunConfig.to_dict()}; the hash is the first line
        status.json          state (running, done, failed, stopped; unsubmitted: the scheduler refused it), epoch,
                             best_success, error, nfe, pid, ...
        environment.json     the software stack and device the run used
        eval.jsonl           one line per evaluation (epoch, success_rate, seeds, per_episode, ...)
        train.jsonl          one line per `train.log_every` steps (loss, lr, seconds_per_step, ...)
        checkpoints/         latest.pt (everything needed to resume; once done, the run's bookkeeping alone),
                             best.pt (the best EMA policy: a hard link to its top/ entry)
        checkpoints/top/     epoch<e>.pt: the EMA policies of the train.keep_top_k best evaluations (run/keep.py:
                             what is kept, at which precision, and the end of a run)
        videos/              epoch<e>-seed<s>.mp4: rollouts of training evaluations (eval.video_episodes)
        export/              model.safetensors + config.yaml: the final EMA policy, loadable without the run;
                             policy.onnx + onnx.json after `omp-bench export --onnx` (its sampler, checked)
        reeval-<ckpt>.json   a fixed checkpoint re-evaluated on fresh seeds (`omp-bench reeval`); top5: each of the
                             top-5 checkpoints, and reeval-<ckpt>-seed<s>.mp4 beside it with --video
        error.log            the traceback of a failed run
        tensorboard/         TensorBoard events, with --logger tensorboard (run/loggers.py)
        wandb/               offline-run-*/: the Weights & Biases run, with --logger wandb
        logger-<name>.json   how far that logger got (last train step and epoch sent; the wandb run id)
        .worker.lock         held by the worker that is writing the folder

Everything here is plain files and YAML/JSON, so reading results (report/, `omp-bench status`) imports no torch.
"""
from __future__ import annotations

import fcntl
import re
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator

from omp_bench.core import store
from omp_bench.core.errors import UserError, unknown

DEFAULT_RESULTS = Path("results/runs")  # relative to where the command runs
CONFIG = "config.yaml"
STATUS = "status.json"
UNSUBMITTED = "unsubmitted"  # status.json's state when the scheduler refused the run's submission (with the reason)
ENVIRONMENT = "environment.json"
EVAL_LOG = "eval.jsonl"
TRAIN_LOG = "train.jsonl"
CHECKPOINTS = "checkpoints"
CHECKPOINT_FILES = {"best": "best.pt", "last": "latest.pt"}  # the names `omp-bench reeval --checkpoint` takes
TOP = "top"  # checkpoints/top/: the top-k evaluations' EMA policies
VIDEOS = "videos"
EXPORT = "export"
EXPORT_WEIGHTS = "model.safetensors"
EXPORT_ONNX = "policy.onnx"  # the sampler as an ONNX graph (model/onnx_export.py)
EXPORT_ONNX_CHECK = "onnx.json"  # how it was checked against torch
ERROR_LOG = "error.log"
TENSORBOARD = "tensorboard"
WANDB = "wandb"
LOCK = ".worker.lock"
SCHEDULER = "scheduler.json"  # the cluster job that runs the folder (Slurm job id, its log), written at submission
LEDGER = "sweep.json"
SEED_PREFIX = "seed"


# -- the path <method>[/<variant>]/<task>/seed<k> -------------------------------------------------------------
@dataclass(frozen=True)
class RunKey:
    """Where a run sits in its experiment folder."""
    method: str
    variant: str  # "" without an ablation grid
    task: str
    seed: int

    @property
    def rel(self) -> str:
        return "/".join(self.parts)

    @property
    def parts(self) -> tuple[str, ...]:
        from omp_bench.envs.tasks import folder_name

        return tuple(p for p in (self.method, self.variant, folder_name(self.task), f"{SEED_PREFIX}{self.seed}")
                     if p)

    def path(self, experiment_dir: Path) -> Path:
        return Path(experiment_dir).joinpath(*self.parts)

    @classmethod
    def parse(cls, rel: Path | str) -> "RunKey | None":
        """<method>[/<variant>]/<task>/seed<k> (relative to the experiment folder) -> its parts; None otherwise."""
        parts = Path(rel).parts
        if len(parts) not in (3, 4) or not re.fullmatch(rf"{SEED_PREFIX}-?\d+", parts[-1]):
            return None
        from omp_bench.envs.tasks import from_folder_name

        return cls(parts[0], parts[1] if len(parts) == 4 else "", from_folder_name(parts[-2]),
                   int(parts[-1][len(SEED_PREFIX):]))


def single_run_dir(results: Path, method: str, task: str, seed: int) -> Path:
    """The folder of `omp-bench train` without --out: the experiment "single"."""
    return RunKey(method, "", task, seed).path(Path(results) / "single")


def find_runs(experiment_dir: Path) -> Iterator[tuple[RunKey, Path]]:
    """Every run folder (one holding a config.yaml at a <method>[/<variant>]/<task>/seed<k> path), sorted."""
    experiment_dir = Path(experiment_dir)
    for cfg_path in sorted(experiment_dir.rglob(CONFIG)):
        key = RunKey.parse(cfg_path.parent.relative_to(experiment_dir))
        if key is not None:
            yield key, cfg_path.parent


# -- the files of one run folder ------------------------------------------------------------------------------
def config_file(run_dir: Path) -> Path:
    return Path(run_dir) / CONFIG


def status_file(run_dir: Path) -> Path:
    return Path(run_dir) / STATUS


def environment_file(run_dir: Path) -> Path:
    return Path(run_dir) / ENVIRONMENT


def eval_log(run_dir: Path) -> Path:
    return Path(run_dir) / EVAL_LOG


def train_log(run_dir: Path) -> Path:
    return Path(run_dir) / TRAIN_LOG


def checkpoint_file(run_dir: Path, which: str) -> Path:
    """which: "best" (checkpoints/best.pt) or "last" (checkpoints/latest.pt)."""
    if which not in CHECKPOINT_FILES:
        raise unknown("checkpoint", which, CHECKPOINT_FILES)
    return Path(run_dir) / CHECKPOINTS / CHECKPOINT_FILES[which]


def export_dir(run_dir: Path) -> Path:
    return Path(run_dir) / EXPORT


def require_export(run_dir: Path) -> Path:
    """The export folder of a run that has finished training, or a one-line error saying what is missing."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"no run folder {run_dir}")
    if not (export_dir(run_dir) / EXPORT_WEIGHTS).exists():
        raise UserError(f"run folder {run_dir} has no {EXPORT}/{EXPORT_WEIGHTS}: a run exports its policy when "
                        "training finishes (omp-bench status)")
    return export_dir(run_dir)


def reeval_file(run_dir: Path, checkpoint: str) -> Path:
    return Path(run_dir) / f"reeval-{checkpoint}.json"


def reeval_video_file(run_dir: Path, checkpoint: str, seed: int) -> Path:
    return Path(run_dir) / f"reeval-{checkpoint}-seed{seed}.mp4"


def eval_video_file(run_dir: Path, epoch: int, seed: int) -> Path:
    return Path(run_dir) / VIDEOS / f"epoch{epoch:06d}-seed{seed}.mp4"


def top_checkpoint_file(run_dir: Path, epoch: int) -> Path:
    return Path(run_dir) / CHECKPOINTS / TOP / f"epoch{epoch:06d}.pt"


def top_checkpoints(run_dir: Path) -> dict[int, Path]:
    """epoch -> checkpoints/top/epoch<e>.pt, for every top-k checkpoint on disk."""
    folder = Path(run_dir) / CHECKPOINTS / TOP
    found = {}
    for p in folder.glob("epoch*.pt") if folder.exists() else ():
        m = re.fullmatch(r"epoch(\d+)\.pt", p.name)
        if m:
            found[int(m.group(1))] = p
    return dict(sorted(found.items()))


def error_log(run_dir: Path) -> Path:
    return Path(run_dir) / ERROR_LOG


def tensorboard_dir(run_dir: Path) -> Path:
    return Path(run_dir) / TENSORBOARD


def wandb_dir(run_dir: Path) -> Path:
    return Path(run_dir) / WANDB


def logger_state_file(run_dir: Path, logger: str) -> Path:
    return Path(run_dir) / f"logger-{logger}.json"


def is_run_dir(run_dir: Path) -> bool:
    return config_file(run_dir).exists()


# -- config.yaml ----------------------------------------------------------------------------------------------
_HASH_LINE = re.compile(r"^config_hash:\s*['\"]?([0-9a-f]+)['\"]?\s*$")


def write_config(run_dir: Path, config_hash: str, config: dict) -> None:
    """The run's config.yaml, unless the folder has one already (the hash goes first: see `config_hash_of`)."""
    path = config_file(run_dir)
    if not path.exists():
        store.atomic_write_yaml(path, {"config_hash": config_hash, "config": config})


def config_hash_of(run_dir: Path) -> str | None:
    """The config hash recorded in a run folder (None: no config yet). Reads only the first line when it can:
    a dry run over hundreds of existing folders should not parse hundreds of YAML files."""
    path = config_file(run_dir)
    if not path.exists():
        return None
    with open(path) as f:
        m = _HASH_LINE.match(f.readline())
    if m:
        return m.group(1)
    return str(store.load_yaml_safe(path).get("config_hash"))


def different_config(run_dir: Path, config_hash: str, hint: str) -> str | None:
    """The message refusing a folder that holds another config (None: no config yet, or the same one)."""
    old = config_hash_of(run_dir)
    if old is None or old == config_hash:
        return None
    return f"run folder {run_dir} holds a different config (hash {old} != {config_hash}); {hint}"


def claim(run_dir: Path, config_hash: str, config: dict, hint: str = "use another --out or remove the folder") \
        -> None:
    """Write config.yaml into a new run folder, or check that an existing one holds the same config."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    message = different_config(run_dir, config_hash, hint)
    if message:
        raise UserError(message)
    write_config(run_dir, config_hash, config)


def read_config_dict(run_dir: Path) -> dict:
    """config.yaml's `config` mapping (a RunConfig.to_dict())."""
    path = config_file(run_dir)
    if not path.exists():
        raise UserError(f"not a run folder (no {CONFIG}): {run_dir}")
    data = store.load_yaml_safe(path)
    if not isinstance(data.get("config"), dict):
        raise UserError(f"corrupt {path}: no 'config' mapping")
    return stored_config(data["config"])


def stored_config(cfg: dict) -> dict:
    """A config mapping as written by an earlier omp-bench (a run folder's config.yaml, an export's), in today's
    names, with settings added since then at the value it ran with. Every reader of a stored config goes here."""
    return _added_settings(_renamed_settings(cfg))


# Settings renamed since a run folder may have been written: (section, old name) -> new name. The value keeps
# its meaning (objective.adaptive_gamma always held MeanFlow's exponent p; methods/meanflow.py refuses the old
# name as input), so an old folder stays readable by table, reeval and status.
STORED_RENAMES = {("objective", "adaptive_gamma"): "adaptive_p"}


def _renamed_settings(cfg: dict) -> dict:
    for (section, old), new in STORED_RENAMES.items():
        values = cfg.get(section)
        if isinstance(values, dict) and old in values and new not in values:
            cfg = {**cfg, section: {(new if k == old else k): v for k, v in values.items()}}
    return cfg


def _added_settings(cfg: dict) -> dict:
    """A setting added since the folder was written gets the value the folder ran with (config.SINCE_ADDED: e.g.
    train.drop_last true, every epoch having dropped its partial last batch), never the new default: the folder
    then reads back, hashes and resumes as what it was."""
    from omp_bench.core.config import SINCE_ADDED, since_added_applies

    for (section, key), earlier in SINCE_ADDED.items():
        values = cfg.get(section)
        if isinstance(values, dict) and key not in values and since_added_applies(section, key, values):
            cfg = {**cfg, section: {**values, key: earlier}}
    return cfg


def read_config(run_dir: Path):
    """The run's RunConfig."""
    from omp_bench.core.config import from_dict

    return from_dict(read_config_dict(run_dir))


# -- status.json and the logs ---------------------------------------------------------------------------------
def read_status(run_dir: Path) -> dict:
    return store.read_json_or_empty(status_file(run_dir))


def write_status(run_dir: Path, **fields: Any) -> None:
    """Update some fields of status.json (atomically: a reader sees the old or the new file)."""
    status = read_status(run_dir)
    status.update(fields)
    store.atomic_write_json(status_file(run_dir), status)


def record_outcome(run_dir: Path, **fields: Any) -> bool:
    """write_status for how a run ended (failed, stopped), on its way out: on a full disk status.json stays as it
    was (and the latest checkpoint is what the same command resumes from), so that the error which ended the run,
    not this write's, is the one reported. Returns whether it was written."""
    try:
        write_status(run_dir, **fields)
    except store.DiskFull:
        return False
    return True


def evaluations(run_dir: Path) -> list[dict]:
    """eval.jsonl's records (a truncated last line, from a killed writer, is skipped)."""
    return store.read_jsonl(eval_log(run_dir))


def read_scheduler(run_dir: Path) -> dict:
    return store.read_json_or_empty(Path(run_dir) / SCHEDULER)


def write_scheduler(run_dir: Path, **fields: Any) -> None:
    store.atomic_write_json(Path(run_dir) / SCHEDULER, fields)


# -- the lock -------------------------------------------------------------------------------------------------
def try_lock(run_dir: Path) -> IO | None:
    """An exclusive, non-blocking lock on the run folder (close the returned file to release it); None when
    another worker holds it."""
    f = open(Path(run_dir) / LOCK, "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


# -- the sweep ledger (sweep.json) ----------------------------------------------------------------------------
def read_ledger(experiment_dir: Path) -> dict:
    return store.read_json_or_empty(Path(experiment_dir) / LEDGER)


def add_to_ledger(experiment_dir: Path, runs: dict[str, dict], invocation: dict) -> None:
    """Add runs (rel -> entry) and the command that planned them to the experiment's ledger: an experiment may
    be filled by several commands, so earlier entries stay."""
    ledger = read_ledger(experiment_dir)
    store.atomic_write_json(Path(experiment_dir) / LEDGER, {
        "experiment": Path(experiment_dir).name, "runs": {**ledger.get("runs", {}), **runs},
        "invocations": ledger.get("invocations", []) + [invocation]})
