"""Plain numpy arrays (a robot's own recordings) -> a dataset in the reference zarr layout (docs/data.md).

    from omp_bench.data.convert import from_numpy
    from_numpy("robot.zarr", point_cloud=pc, state=qpos, action=act, episode_ends=np.cumsum(lengths))

or, with the arrays saved in one .npz under those names, `omp-bench data from-numpy arrays.npz --out robot.zarr`.
Every array is cast to the layout's dtype and checked as a dataset given to `train --dataset` is (zarr_io's
check_layout: ranks, one row count, increasing episode ends, finite values) before anything is written; the
dataset is written beside its place and renamed into it, and an existing path is never overwritten.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from omp_bench.core import preflight, store
from omp_bench.core.errors import UserError
from omp_bench.data import zarr_io

# The arrays of the layout and the dtype each is stored at (the references' own): float32 values, uint8 images.
DTYPES = {"point_cloud": np.float32, "state": np.float32, "action": np.float32, "img": np.uint8,
          "depth": np.float32}
OPTIONAL = ("img", "depth")
ARRAYS = (*zarr_io.REQUIRED_KEYS, *OPTIONAL, "episode_ends")


def _cast(name: str, value, dtype) -> np.ndarray:
    """`value` as a numpy array of `dtype`; an image of values outside uint8 (floats in [0, 1], say) is refused
    rather than wrapped around."""
    a = np.asarray(value)
    if not np.issubdtype(a.dtype, np.number) and a.dtype != np.bool_:
        raise UserError(f"array {name} holds {a.dtype} values, not numbers")
    if dtype == np.uint8 and a.dtype != np.uint8 and a.size and (a.min() < 0 or a.max() > 255
                                                                 or not np.all(np.mod(a, 1) == 0)):
        raise UserError(f"array {name} must hold whole numbers in 0..255 (uint8 rgb), not {a.dtype} values in "
                        f"[{a.min():g}, {a.max():g}]")
    return a.astype(dtype, copy=False)


def checked_arrays(point_cloud, state, action, episode_ends, img=None, depth=None) -> tuple[dict, np.ndarray]:
    """The arrays at the layout's dtypes and the episode ends as int64, checked (zarr_io.check_layout)."""
    given = {"point_cloud": point_cloud, "state": state, "action": action, "img": img, "depth": depth}
    arrays = {k: _cast(k, v, DTYPES[k]) for k, v in given.items() if v is not None}
    ends = np.asarray(episode_ends)
    if not np.issubdtype(ends.dtype, np.integer):
        raise UserError(f"array episode_ends holds {ends.dtype} values; it must hold whole row counts (int), the "
                        f"cumulative end of each episode, e.g. np.cumsum(episode_lengths)")
    zarr_io.check_layout(None, arrays, ends.astype(np.int64))
    return arrays, ends.astype(np.int64)


def from_numpy(out: Path | str, point_cloud, state, action, episode_ends, img=None, depth=None) -> dict[str, int]:
    """Write the dataset at `out` (a new path); returns its sizes (zarr_io.sizes). point_cloud (N, P, 3 or 6),
    state (N, D), action (N, A), episode_ends (E,) the cumulative end row of each episode; optional img
    (N, H, W, 3) uint8 and depth (N, H, W)."""
    out = Path(out).expanduser()
    preflight.new_folder_path(out, "dataset")
    arrays, ends = checked_arrays(point_cloud, state, action, episode_ends, img, depth)
    with store.replacing_dir(out, overwrite=False) as tmp:  # never another conversion's, done meanwhile
        zarr_io.write_dataset(tmp, arrays, ends)
    return zarr_io.sizes(out)


def from_npz(npz: Path | str, out: Path | str) -> dict[str, int]:
    """`from_numpy` of the arrays saved in one .npz (np.savez) under the layout's names."""
    npz = Path(npz).expanduser()
    if not npz.is_file():
        raise UserError(f"missing file: {npz}")
    try:
        with np.load(npz, allow_pickle=False) as f:
            loaded = {k: f[k] for k in f.files}
    except (ValueError, OSError) as exc:
        raise UserError(f"{npz} is not a readable .npz of numeric arrays ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None
    unknown = sorted(set(loaded) - set(ARRAYS))
    if unknown:
        raise UserError(f"{npz}: unknown array {unknown[0]!r}; allowed: {', '.join(ARRAYS)}")
    missing = [k for k in (*zarr_io.REQUIRED_KEYS, "episode_ends") if k not in loaded]
    if missing:
        raise UserError(f"{npz}: missing array {missing[0]!r}; needed: {', '.join(zarr_io.REQUIRED_KEYS)}, "
                        f"episode_ends (optional: {', '.join(OPTIONAL)})")
    return from_numpy(out, **loaded)


def describe(sizes: dict[str, int]) -> str:
    """`12 episodes, 960 steps: action 7-D, state 9-D, clouds of 512 points x 3 channels`"""
    return (f"{sizes['episodes']} episodes, {sizes['rows']} steps: action {sizes['action']}-D, state "
            f"{sizes['state']}-D, clouds of {sizes['points']} points x {sizes['channels']} channels")
