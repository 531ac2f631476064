"""Exact farthest point sampling, compiled by numba: the indices fpsample.fps_sampling (1.0.2) returns, in its
order, 2.1-2.7x faster on the evaluator's clouds (CPU time; docs/results.md).

The same arithmetic as fpsample's exact loop, step for step: float32 squared distances summed x, y, z in that order
(no fused multiply-add: numba compiles without fast-math), a point's distance to the chosen set lowered only when
strictly smaller, and the next point the LAST one holding the largest distance (fpsample's `>=` scan). Those three
decide ties and rounding, so the indices are equal, not merely as far apart (tests/envs/test_fps.py holds them to
fpsample's on clouds of every family and on clouds with repeated points). Compiled once per machine: numba caches
the machine code beside this file, or under NUMBA_CACHE_DIR where that is read-only."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _fps(x: np.ndarray, y: np.ndarray, z: np.ndarray, n: int, start: int) -> np.ndarray:  # float32 (P,) each
    p = x.shape[0]
    nearest = np.full(p, np.inf, dtype=np.float32)  # each point's squared distance to the chosen set
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = start
    last = start
    for k in range(1, n):
        cx, cy, cz = x[last], y[last], z[last]
        for i in range(p):
            dx = x[i] - cx
            dy = y[i] - cy
            dz = z[i] - cz
            d = dx * dx + dy * dy + dz * dz
            if d < nearest[i]:
                nearest[i] = d
        far = np.float32(-1.0)
        for i in range(p):
            if nearest[i] >= far:
                far = nearest[i]
                last = i
        chosen[k] = last
    return chosen


def farthest_point_indices(xyz: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """n indices of `xyz` (P >= n points, 3 coordinates) by exact FPS from `start`, in selection order."""
    pts = np.ascontiguousarray(xyz, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"farthest point sampling needs (P, 3) points, got shape {pts.shape}")
    if not 0 < n <= len(pts) or not 0 <= start < len(pts):
        raise ValueError(f"farthest point sampling of {n} from {len(pts)} points starting at {start}")
    x, y, z = (np.ascontiguousarray(pts[:, j]) for j in range(3))  # one array a coordinate: a third faster
    return _fps(x, y, z, int(n), int(start))


def warm() -> None:
    """Load (or compile) the machine code now: a worker calls it while it starts, so that its first episode does not
    wait for it (about 0.4 s from numba's cache, 2 s to compile)."""
    _fps(*(np.zeros(1, dtype=np.float32),) * 3, 1, 0)
