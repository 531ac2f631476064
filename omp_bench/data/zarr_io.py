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
    n = len(arrays[keys[0]])
    if any(len(a) != n for a in arrays.values()) or len(ends) == 0 or ends[-1] != n or np.any(np.diff(ends) <= 0):
        raise UserError(f"corrupt dataset {path}: array lengths and episode_ends disagree "
                        f"(rows {n}, last episode end {ends[-1] if len(ends) else None})")
    return arrays, ends
