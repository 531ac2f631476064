"""The reference zarr layout (DP3, FlowPolicy and MP1 share it), written as zarr format 2 so that their code
(zarr 2.12) reads our datasets and we read theirs unchanged.

    data/point_cloud float32 (N, P, 6)   data/state float32 (N, D)   data/action float32 (N, A)
    data/img uint8 (N, H, W, 3)          data/depth float32 (N, H, W) data/full_state float32 (N, S) (Meta-World)
    meta/episode_ends int64 (E,)         cumulative end indices: episode k is rows [ends[k-1], ends[k])
Chunks of 100 rows, Blosc zstd level 3 with byte shuffle.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
from numcodecs import Blosc

from omp_bench.core import store
from omp_bench.core.errors import UserError

CHUNK_ROWS = 100
REQUIRED_KEYS = ("point_cloud", "state", "action")
COMPRESSOR = Blosc(cname="zstd", clevel=3, shuffle=Blosc.SHUFFLE)


def write_dataset(path: Path, arrays: dict[str, np.ndarray], episode_ends: np.ndarray) -> None:
    """A full disk is store.DiskFull naming the dataset (the demos cache writes it into a temporary folder, which
    its caller removes)."""
    with store.no_space_is_disk_full(path):
        root = zarr.open_group(str(path), mode="w", zarr_format=2)
        data = root.require_group("data")
        meta = root.require_group("meta")
        for key, value in arrays.items():
            value = np.ascontiguousarray(value)
            arr = data.create_array(key, shape=value.shape, chunks=(CHUNK_ROWS, *value.shape[1:]),
                                    dtype=value.dtype, compressors=COMPRESSOR)
            arr[...] = value
        ends = np.asarray(episode_ends, dtype=np.int64)
        arr = meta.create_array("episode_ends", shape=ends.shape, chunks=ends.shape, dtype=np.int64,
                                compressors=COMPRESSOR)
        arr[...] = ends


def read_dataset(path: Path, keys=REQUIRED_KEYS) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Load the named arrays into memory, with a one-line error for a missing or corrupt dataset: whatever zarr or
    numcodecs raise while opening or decoding an array (an object dtype behind the pickle codec, a damaged chunk)
    is refused naming that array."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing dataset: {path}")
    try:
        root = zarr.open_group(str(path), mode="r")
        data, meta = root["data"], root["meta"]
        if not (isinstance(data, zarr.Group) and isinstance(meta, zarr.Group)):
            raise TypeError("data/ and meta/ must be groups")
    except Exception as exc:  # zarr raises several types for a folder that is not a dataset
        raise UserError(f"corrupt dataset {path}: not a zarr group with data/ and meta/ ({type(exc).__name__})") \
            from None
    opened = {f"data/{k}": _open_array(path, data, "data", k) for k in keys}
    opened["meta/episode_ends"] = _open_array(path, meta, "meta", "episode_ends")
    missing = [name.removeprefix("data/") for name, a in opened.items() if a is None]
    if missing:
        raise UserError(f"corrupt dataset {path}: missing {', '.join(missing)}; "
                        f"the reference layout needs data/{{{','.join(REQUIRED_KEYS)}}} and meta/episode_ends")
    arrays = {k: _read_array(path, f"data/{k}", opened[f"data/{k}"]) for k in keys}
    ends = _read_array(path, "meta/episode_ends", opened["meta/episode_ends"]).astype(np.int64)
    check_layout(path, arrays, ends)
    return arrays, ends


def sizes(path: Path) -> dict[str, int]:
    """A dataset's sizes from its arrays' metadata alone (no chunk is read): action, state, points, channels,
    rows and episodes. Planning (a sweep's disk budget) sizes the network from these; training reads the arrays
    themselves, checked by read_dataset, whose one-line error also answers a dataset whose metadata is wrong."""
    try:
        root = zarr.open_group(str(path), mode="r")
        shapes = {k: root[f"data/{k}"].shape for k in REQUIRED_KEYS}
        episodes = root["meta/episode_ends"].shape[0]
        well_formed = all(len(shapes[k]) == RANKS[k] for k in REQUIRED_KEYS)
    except Exception:
        well_formed = False
    if not well_formed:
        read_dataset(path)  # raises the UserError naming what is wrong
        raise UserError(f"corrupt dataset {path}: its arrays' metadata is not the reference layout")
    return {"action": shapes["action"][1], "state": shapes["state"][1], "points": shapes["point_cloud"][1],
            "channels": shapes["point_cloud"][2], "rows": shapes["action"][0], "episodes": episodes}


def _zarr_failure(path: Path, name: str, exc: Exception) -> UserError:
    reason = str(exc).splitlines()[0][:200] if str(exc) else ""
    return UserError(f"corrupt dataset {path}: zarr cannot read {name} ({type(exc).__name__}: {reason})")


def _open_array(path: Path, group, group_name: str, key: str):
    """group[key] as a zarr array, None when the group has no such member. Opening parses the array's metadata,
    where zarr refuses what it has no data type or codec for."""
    try:
        member = group[key]
    except KeyError:
        return None
    except Exception as exc:
        raise _zarr_failure(path, f"{group_name}/{key}", exc) from None
    if not isinstance(member, zarr.Array):
        raise UserError(f"corrupt dataset {path}: {group_name}/{key} is a group, not an array")
    return member


def _read_array(path: Path, name: str, array) -> np.ndarray:
    try:
        return np.asarray(array[...])
    except Exception as exc:  # a chunk that its codecs cannot decode
        raise _zarr_failure(path, name, exc) from None


RANKS = {"point_cloud": 3, "state": 2, "action": 2, "img": 4, "depth": 3}  # rows x points x channels, rows x D, ...
SHAPES = {"point_cloud": "(rows, points, 3 or 6)", "state": "(rows, state dim)", "action": "(rows, action dim)",
          "img": "(rows, height, width, 3)", "depth": "(rows, height, width)"}
FINITE = ("action", "state", "point_cloud")  # what training reads: one NaN there makes every loss NaN


def check_layout(path: Path | None, arrays: dict[str, np.ndarray], ends: np.ndarray) -> None:
    """The reference layout's invariants, each refused with one line naming the array: ranks and shapes, one row
    count, episode_ends increasing and ending at the last row, and no NaN or inf in actions, states or points.
    `path` None: arrays about to be written (data.convert), not yet a dataset."""
    def bad(message: str) -> UserError:
        return UserError(f"corrupt dataset {path}: {message}" if path is not None else
                         f"bad arrays for a dataset: {message}")

    for key, a in arrays.items():
        if key in RANKS and a.ndim != RANKS[key]:
            raise bad(f"data/{key} has shape {a.shape}; expected {SHAPES[key]}")
        if key in FINITE and not np.issubdtype(a.dtype, np.number):
            raise bad(f"data/{key} holds {a.dtype} values, not numbers")
    img = arrays.get("img")
    if img is not None and img.shape[3] != 3:
        raise bad(f"data/img has shape {img.shape}; expected {SHAPES['img']} (rgb)")
    pc = arrays.get("point_cloud")
    if pc is not None and (pc.shape[2] not in (3, 6) or pc.shape[1] < 1):
        raise bad(f"data/point_cloud has shape {pc.shape}; expected {SHAPES['point_cloud']} (xyz or xyz+rgb)")
    rows = {key: len(a) for key, a in arrays.items()}
    n = next(iter(rows.values()))
    if len(set(rows.values())) > 1:
        raise bad("its arrays have different row counts: " + ", ".join(f"data/{k} {r}" for k, r in rows.items()))
    if ends.ndim != 1 or len(ends) == 0:
        raise bad(f"meta/episode_ends has shape {ends.shape}; expected (episodes,) with at least one episode")
    steps = np.diff(np.concatenate([[0], ends]))
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise bad(f"meta/episode_ends must increase from above 0: episode_ends[{k}]={ends[k]} after "
                  f"{ends[k - 1] if k else 0}")
    if ends[-1] != n:
        raise bad(f"meta/episode_ends ends at row {ends[-1]}, but the arrays have {n} rows")
    for key in FINITE:
        if key in arrays:
            finite = np.isfinite(arrays[key].reshape(n, -1)).all(axis=1)
            if not finite.all():
                rows_bad = np.flatnonzero(~finite)
                shown = ", ".join(map(str, rows_bad[:5])) + (" ..." if len(rows_bad) > 5 else "")
                raise bad(f"data/{key} has NaN or inf in {len(rows_bad)} of {n} rows (first: {shown})")


def content_hash(path: Path) -> str:
    """SHA-256 of a dataset's arrays (every array of data/ and meta/: name, dtype, shape and values), not of its
    files: two builds of the same data hash alike whatever their chunks' compressed bytes or attributes."""
    import hashlib

    root = zarr.open_group(str(path), mode="r")
    digest = hashlib.sha256()
    for group in ("data", "meta"):
        for name, array in sorted(root[group].arrays()):
            values = np.ascontiguousarray(array[...])
            digest.update(f"{group}/{name} {values.dtype.str} {values.shape}\n".encode())
            digest.update(values.tobytes())
    return digest.hexdigest()
