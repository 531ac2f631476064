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

from omp_bench.core.errors import UserError

CHUNK_ROWS = 100
REQUIRED_KEYS = ("point_cloud", "state", "action")
COMPRESSOR = Blosc(cname="zstd", clevel=3, shuffle=Blosc.SHUFFLE)


def write_dataset(path: Path, arrays: dict[str, np.ndarray], episode_ends: np.ndarray) -> None:
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data = root.require_group("data")
    meta = root.require_group("meta")
    for key, value in arrays.items():
        value = np.ascontiguousarray(value)
        arr = data.create_array(key, shape=value.shape, chunks=(CHUNK_ROWS, *value.shape[1:]), dtype=value.dtype,
                                compressors=COMPRESSOR)
        arr[...] = value
    ends = np.asarray(episode_ends, dtype=np.int64)
    arr = meta.create_array("episode_ends", shape=ends.shape, chunks=ends.shape, dtype=np.int64,
                            compressors=COMPRESSOR)
    arr[...] = ends


def read_dataset(path: Path, keys=REQUIRED_KEYS) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Load the named arrays into memory, with a one-line error for a missing or corrupt dataset."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing dataset: {path}")
    try:
        root = zarr.open_group(str(path), mode="r")
        data, meta = root["data"], root["meta"]
    except Exception as exc:  # zarr raises several types for a folder that is not a dataset
        raise UserError(f"corrupt dataset {path}: not a zarr group with data/ and meta/ ({type(exc).__name__})") \
            from None
    missing = [k for k in (*keys, ) if k not in data]
    if "episode_ends" not in meta:
        missing.append("meta/episode_ends")
    if missing:
        raise UserError(f"corrupt dataset {path}: missing {', '.join(missing)}; "
                        f"the reference layout needs data/{{{','.join(REQUIRED_KEYS)}}} and meta/episode_ends")
    try:
        arrays = {k: np.asarray(data[k][...]) for k in keys}
        ends = np.asarray(meta["episode_ends"][...], dtype=np.int64)
    except Exception as exc:
        raise UserError(f"corrupt dataset {path}: cannot read its arrays ({type(exc).__name__}: {exc})") from None
    check_layout(path, arrays, ends)
    return arrays, ends


RANKS = {"point_cloud": 3, "state": 2, "action": 2}  # rows x points x channels, rows x D, rows x A
SHAPES = {"point_cloud": "(rows, points, 3 or 6)", "state": "(rows, state dim)", "action": "(rows, action dim)"}
FINITE = ("action", "state", "point_cloud")  # what training reads: one NaN there makes every loss NaN


def check_layout(path: Path, arrays: dict[str, np.ndarray], ends: np.ndarray) -> None:
    """The reference layout's invariants, each refused with one line naming the array: ranks and shapes, one row
    count, episode_ends increasing and ending at the last row, and no NaN or inf in actions, states or points."""
    def bad(message: str) -> UserError:
        return UserError(f"corrupt dataset {path}: {message}")

    for key, a in arrays.items():
        if key in RANKS and a.ndim != RANKS[key]:
            raise bad(f"data/{key} has shape {a.shape}; expected {SHAPES[key]}")
        if key in FINITE and not np.issubdtype(a.dtype, np.number):
            raise bad(f"data/{key} holds {a.dtype} values, not numbers")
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
