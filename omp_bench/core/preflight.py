"""Checks of a command's inputs before it writes anything: output paths of the right kind and the device asked for.

A command calls these up front (a sweep at planning, so `--dry-run` reports them too), so that a bad option is a
one-line UserError and leaves nothing on disk, never a traceback half-way through a run.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from omp_bench.core.errors import UserError

CUDA = re.compile(r"^cuda(:(\d+))?$")


def _blocking_file(path: Path) -> Path | None:
    """The first ancestor of `path` that exists and is not a folder (nothing could be created below it)."""
    for parent in reversed(Path(path).parents):
        if parent.exists() and not parent.is_dir():
            return parent
    return None


def folder_path(path: Path, what: str) -> Path:
    """`path` can be (or already is) a folder: not an existing file, and no file above it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{what} {path} is a file; it must be a folder (or not exist yet)")
    blocker = _blocking_file(path)
    if blocker is not None:
        raise UserError(f"{what} {path}: {blocker} is a file, so no folder can be made below it")
    return path


def new_folder_path(path: Path, what: str) -> Path:
    """`path` can be made as a new folder (a dataset written there): nothing is there yet, and no file above it.
    What exists is never written over (zarr's mode "w" would empty a folder first)."""
    path = folder_path(path, what)  # a file there: say so
    if path.exists():
        raise UserError(f"{what} {path} exists; give a new path (nothing was written)")
    return path


def existing_folder(path: Path, what: str) -> Path:
    """`path` is a folder that exists (one to read from)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing {what}: {path}")
    if not path.is_dir():
        raise UserError(f"{what} {path} is a file; it must be a folder")
    return path


def file_path(path: Path, what: str) -> Path:
    """`path` can be written as a file: not an existing folder, and no file above it."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path} is a folder; it must be a file name")
    blocker = _blocking_file(path)
    if blocker is not None:
        raise UserError(f"{what} {path}: {blocker} is a file, so nothing can be written below it")
    return path


def gpus_given(environ=None) -> list[str] | None:
    """The GPUs a scheduler or the sweep gave this process (CUDA_VISIBLE_DEVICES: the local pool, Slurm's gres and
    Ray set it), as its entries; [] when it names none (empty, -1, Slurm's NoDevFiles); None when it is unset."""
    environ = os.environ if environ is None else environ
    if "CUDA_VISIBLE_DEVICES" not in environ:
        return None
    entries = [g.strip() for g in environ["CUDA_VISIBLE_DEVICES"].split(",")]
    return [g for g in entries if g and g not in ("-1", "NoDevFiles")]


def no_cuda_reason() -> str:
    """Why torch sees no CUDA here, in its own words (a CPU build, no driver, a driver that fails to start)."""
    import torch

    if torch.version.cuda is None:
        return f"torch {torch.__version__} is built without CUDA"
    try:
        torch.cuda.init()  # raises the error that is_available() keeps to itself
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ''}"
    return f"torch {torch.__version__} finds no CUDA device"


def auto_choice() -> tuple[str, str]:
    """What `auto` resolves to here, and why, in words for stderr and environment.json."""
    import torch

    if torch.cuda.is_available():
        return "cuda", f"CUDA available ({torch.cuda.device_count()} device(s); cuda:0 is " \
                       f"{torch.cuda.get_device_name(0)})"
    return "cpu", f"no CUDA here: {no_cuda_reason()}"


def device(requested: str, what: str = "device") -> str:
    """The torch device for `requested` (auto: cuda when available, else cpu); a CUDA device that this machine
    does not have is refused, and so is `auto` on the CPU in a process that was given a GPU (gpus_given): a run
    asked for a GPU never falls back to the CPU, where a paper-size step takes seconds. Imports torch for any
    device but cpu."""
    requested = str(requested)
    if requested == "cpu":
        return requested
    match = CUDA.match(requested)
    if requested not in ("auto", "mps") and match is None:
        raise UserError(f"unknown {what} {requested!r}; allowed: auto, cpu, mps, cuda, cuda:N")
    import torch

    if requested == "auto":
        chosen, why = auto_choice()
        if chosen == "cpu" and gpus_given():
            raise UserError(f"{what} auto: this process was given GPU(s) (CUDA_VISIBLE_DEVICES="
                            f"{os.environ['CUDA_VISIBLE_DEVICES']}) but {why}; it does not fall back to the CPU "
                            f"(train.device=cpu trains there)")
        return chosen
    if requested == "mps":
        if not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
            raise UserError(f"{what} 'mps' is not available on this machine; use cpu")
        return requested
    if not torch.cuda.is_available():
        raise UserError(f"{what} {requested!r} asked for, but CUDA is not available here ({no_cuda_reason()}); "
                        f"use --device cpu or auto")
    index = int(match.group(2) or 0)
    if index >= torch.cuda.device_count():
        raise UserError(f"{what} {requested!r}: this machine has {torch.cuda.device_count()} CUDA device(s) "
                        f"(cuda:0..cuda:{torch.cuda.device_count() - 1})")
    return requested


def run_inputs(cfg, run_dir: Path) -> str:
    """What a run can refuse before its folder is made (so a refused run leaves nothing on disk): the folder path,
    the device, the dataset. Returns the torch device."""
    folder_path(run_dir, "run folder")
    if cfg.data.dataset is not None:
        dataset(Path(cfg.data.dataset).expanduser(), cfg.train.train_points,
                None if cfg.without_simulator else cfg.task, cfg.network.pc_channels)
    return device(cfg.train.device, "train.device")  # last: it imports torch


def dataset(path: Path, train_points: int | None = None, task: str | None = None, channels: int = 3) -> None:
    """A dataset given by the user (--dataset, data.dataset) holds the reference layout with finite values
    (zarr_io's checks), clouds of at least train.train_points points and `channels` channels (rgb too for
    network.use_pc_color), and the action and state sizes of `task` (a policy trained on 7-D actions cannot act
    in a 4-D task: refused here, not at its first evaluation). `task` None: a run without a simulator, which
    takes the sizes the data has."""
    from omp_bench.data.zarr_io import read_dataset

    arrays, _ = read_dataset(path, keys=("point_cloud", "state", "action"))
    stored = arrays["point_cloud"].shape[1]
    if train_points is not None and train_points > stored:
        raise UserError(f"train.train_points={train_points} must be <= the {stored} points per cloud of dataset "
                        f"{path}")
    if arrays["point_cloud"].shape[2] < channels:
        raise UserError(f"dataset {path} has xyz clouds ({arrays['point_cloud'].shape[2]} channels), but "
                        f"network.use_pc_color=true needs xyz+rgb ({channels}); set it false or give a dataset "
                        f"with colours")
    if task is not None:  # None: a dataset's label (no simulator), which takes the sizes the data has
        from omp_bench.envs import tasks

        for key, wanted in zip(("action", "state"), tasks.dims(task)):
            size = arrays[key].shape[1]
            if size != wanted:
                raise UserError(f"dataset {path} has {size}-D data/{key}, but task {task} takes {wanted}-D "
                                f"{key}s; give a dataset recorded on {task}")
