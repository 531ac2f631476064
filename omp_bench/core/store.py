"""Files on disk: atomic writes, locks, jsonl logs, small state files and the cache folder (the run folder's own
names are in omp_bench.core.rundir)."""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import yaml


def cache_dir(kind: str) -> Path:
    """~/.cache/omp-bench/<kind>, or $OMP_BENCH_CACHE/<kind>."""
    root = Path(os.environ.get("OMP_BENCH_CACHE", Path.home() / ".cache" / "omp-bench"))
    path = root / kind
    path.mkdir(parents=True, exist_ok=True)
    return path


def _umask_mode() -> int:
    """The mode an ordinary open() would give a new file (mkstemp's own 0600 would hide results from a group)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def replacing(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary file beside `path` (ordinary permissions) to write; renamed onto `path` when the block ends
    without an error, removed otherwise: readers see the old or the new file, never half of one. `suffix`: for a
    writer that picks its format by the file's extension (ffmpeg)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    os.chmod(tmp, _umask_mode())  # mkstemp's 0600 is for temporaries; the result is an ordinary file
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename: readers see the old or the new file."""
    with replacing(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


def atomic_write_yaml(path: Path, data: Any) -> None:
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))


def atomic_torch_save(obj: Any, path: Path) -> None:
    import torch

    with replacing(path) as tmp:
        torch.save(obj, tmp)


def atomic_link(src: Path, dst: Path) -> None:
    """dst becomes the same file as src: a hard link (no second copy of the bytes), or a copy where the filesystem
    has no hard links; readers of dst see the old or the new file."""
    with replacing(dst) as tmp:
        os.unlink(tmp)
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def append_jsonl(path: Path, record: dict) -> None:
    """One line per record, flushed and fsynced: a killed process leaves at most a truncated last line."""
    with open(path, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: Path) -> list[dict]:
    """Every complete line; a truncated last line (a killed writer) is skipped, not fatal."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def rewrite_jsonl(path: Path, records: list[dict]) -> None:
    atomic_write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive advisory lock (fcntl): two processes generating the same dataset produce it once."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def replace_dir(tmp: Path, final: Path) -> None:
    """Move a fully written folder into place; an older one is swapped out first so readers never see a mix."""
    if final.exists():
        old = final.with_name(final.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


# -- small state files ----------------------------------------------------------------------------------------
def read_json_or_empty(path: Path) -> dict:
    """A small state file (status.json, sweep.json): {} when absent or half-written by a killed process."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}


def load_yaml_safe(path: Path) -> dict:
    from omp_bench.core.errors import UserError

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise UserError(f"cannot read {path}: {type(exc).__name__}") from None
    if not isinstance(data, dict):
        raise UserError(f"corrupt {path}: expected a mapping")
    return data
