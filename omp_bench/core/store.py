"""Files on disk: atomic writes, locks, jsonl logs, small state files and the cache folder (the run folder's own
names are in omp_bench.core.rundir)."""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

import yaml

from omp_bench.core.errors import UserError


def cache_dir(kind: str) -> Path:
    """~/.cache/omp-bench/<kind>, or $OMP_BENCH_CACHE/<kind>."""
    root = Path(os.environ.get("OMP_BENCH_CACHE", Path.home() / ".cache" / "omp-bench"))
    path = root / kind
    path.mkdir(parents=True, exist_ok=True)
    return path


def _umask() -> int:
    """This process's umask: the bits an ordinary open() or mkdir() leaves out of a new file's mode (mkstemp's
    0600 and mkdtemp's 0700 would hide results from a group)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


class DiskFull(UserError):
    """A write the filesystem had no room for (or a quota refused): one line naming the file and the space it
    needed. Whatever was half-written is gone again, so the folder holds only whole files."""


NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def _no_space(exc: BaseException | None) -> bool:
    """`exc`, or an error it was raised from: torch.save reports a full disk as a RuntimeError whose context is
    the OSError."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError) and exc.errno in NO_SPACE:
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def megabytes(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e5 else f"{n} bytes"


def disk_full(path: Path, needed: int | None) -> DiskFull:
    free = megabytes(shutil.disk_usage(Path(path).parent).free)
    return DiskFull(f"no space left on device to write {path}: "
                    + (f"it needs {megabytes(needed)}, {free} free there" if needed is not None else f"{free} free"))


@contextlib.contextmanager
def no_space_is_disk_full(path: Path, needed: Callable[[], int] | None = None) -> Iterator[None]:
    """A full disk inside the block is DiskFull for `path`; `needed()` gives the bytes the write needed (None: not
    known, as for a compressed zarr dataset)."""
    try:
        yield
    except Exception as exc:
        if isinstance(exc, DiskFull) or not _no_space(exc):  # a DiskFull from within names its own file
            raise
        raise disk_full(path, needed() if needed else None) from None


@contextlib.contextmanager
def replacing(path: Path, suffix: str = ".tmp", needed: Callable[[], int] | None = None) -> Iterator[Path]:
    """A temporary file beside `path` (ordinary permissions) to write; renamed onto `path` when the block ends
    without an error, removed otherwise: readers see the old or the new file, never half of one. `suffix`: for a
    writer that picks its format by the file's extension (ffmpeg). A full disk is DiskFull (with the bytes
    `needed()` counts), raised once the temporary file is gone (the block must have closed it: space held by an
    open file is not freed by its removal)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with no_space_is_disk_full(path, needed):
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        os.close(fd)
        try:
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 is for temporaries; the result is an ordinary file
            yield Path(tmp)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename: readers see the old or the new file."""
    with replacing(path, needed=lambda: len(data)) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


def atomic_write_yaml(path: Path, data: Any) -> None:
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))


class _ByteCounter:
    """A file-like sink that only counts what torch.save writes: the size a checkpoint needs on disk."""

    def __init__(self):
        self.size = 0

    def write(self, data) -> int:
        self.size += len(data)
        return len(data)

    def flush(self) -> None:
        pass


def _torch_size(obj: Any) -> int:
    import torch

    counter = _ByteCounter()
    torch.save(obj, counter)
    return counter.size


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save through a file object of ours, so that a failed write's file is closed (and its space freed)
    before the temporary is removed; torch's own writer for a path keeps it open in the exception's frames."""
    import torch

    with replacing(path, needed=lambda: _torch_size(obj)) as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())


def atomic_link(src: Path, dst: Path) -> None:
    """dst becomes the same file as src: a hard link (no second copy of the bytes), or a copy where the filesystem
    has no hard links; readers of dst see the old or the new file."""
    with replacing(dst, needed=lambda: Path(src).stat().st_size) as tmp:  # the size a copy needs
        os.unlink(tmp)
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def append_jsonl(path: Path, record: dict) -> None:
    """One line per record, fsynced. Never a torn line: a write cut short (a full disk: DiskFull; a stop signal)
    is cut back off the file, which ends at its last whole line (a kill -9 may still leave a truncated one,
    which read_jsonl skips)."""
    data = (json.dumps(record, sort_keys=True) + "\n").encode()
    with no_space_is_disk_full(path, lambda: len(data)), open(path, "ab", buffering=0) as f:
        end = f.seek(0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:
                view = view[f.write(view):]
            os.fsync(f.fileno())
        except BaseException:
            os.ftruncate(f.fileno(), end)
            raise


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


@contextlib.contextmanager
def replacing_dir(path: Path, overwrite: bool = True) -> Iterator[Path]:
    """A new temporary folder beside `path` (its own name: two writers of one target never share it; ordinary
    permissions) to write; swapped in for `path` (replace_dir) when the block ends without an error, removed
    otherwise: readers see the old or the new folder, never half of one. overwrite=False: a `path` that appeared
    meanwhile (another writer's) is kept and the new folder refused in one line. A full disk is DiskFull, raised
    once the temporary folder is gone (a DiskFull from within, naming the file it was writing, as it came)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with no_space_is_disk_full(path):
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
        try:
            os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 is for temporaries; the result is an ordinary folder
            yield tmp
            if overwrite:
                replace_dir(tmp, path)
            else:
                _rename_new(tmp, path)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def _rename_new(tmp: Path, final: Path) -> None:
    """Rename tmp to final unless something is there (rename(2) takes the place of an empty folder only)."""
    try:
        os.rename(tmp, final)
    except OSError as exc:
        if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR):
            raise
        raise UserError(f"{final} was written by someone else meanwhile; it is kept, and this one is not "
                        f"(give a new path)") from None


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
