"""How a training process's host memory is allocated: freed memory is kept for the next step, not handed back.

A CPU training step allocates and frees the same large tensors every step (the quick step's encoder features,
(128, 256, 128) float32, 16 MB each). glibc serves a block that large with mmap and returns it with munmap, and
trims the heap's freed top back to the kernel, so each step faulted its memory in afresh: about 7,100-9,800 page
faults a quick step (2-core CPU), against about 650 with the settings below, which keep freed memory in the heap
for the next step, as PyTorch's CUDA caching allocator keeps device memory (docs/results.md has the step times).
The price is that the process's resident memory stays at its peak, which every step reaches again anyway.

Only glibc has mallopt; elsewhere (macOS, musl) nothing changes and `retain_freed_memory` says so.
"""
from __future__ import annotations

import ctypes
import ctypes.util

# mallopt's parameters (glibc malloc.h)
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
# Blocks below this come from the heap, not mmap: glibc's own ceiling for the threshold on 64-bit (32 MiB), which
# it also reaches by itself once a freed mmap'd block was that large; above it, a block still gets its own mapping.
MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 1024 * 1024 * 1024  # freed heap top kept up to 1 GiB
TOP_PAD = 64 * 1024 * 1024  # the heap grows 64 MiB at a time

_applied: str | None = None


def retain_freed_memory() -> str:
    """Keep freed host memory in this process's heap (glibc); returns what was done, for environment.json."""
    global _applied
    if _applied is not None:
        return _applied
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        _applied = "system default (no glibc mallopt)"
        return _applied
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    done = all(mallopt(param, value) == 1 for param, value in
               ((M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_TOP_PAD, TOP_PAD)))
    kept = (f"glibc, freed memory kept: mmap threshold {MMAP_THRESHOLD >> 20} MiB, trim threshold "
            f"{TRIM_THRESHOLD >> 20} MiB, top pad {TOP_PAD >> 20} MiB")
    _applied = kept if done else "system default (mallopt refused)"
    return _applied
