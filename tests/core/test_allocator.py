"""A training process keeps freed host memory for its next step (core/allocator.py): glibc's page faults, counted."""
import platform
import subprocess
import sys

import pytest

from omp_bench.core import allocator

# Four 12 MiB blocks allocated, written and freed five times, as a training step's large tensors are each step:
# prints the page faults of each round after the first.
ROUNDS = """
import ctypes, resource, sys
if sys.argv[1] == "keep":
    from omp_bench.core.allocator import retain_freed_memory
    print(retain_freed_memory(), file=sys.stderr)
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]
libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
size, faults = 12 * 2**20, []
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [libc.malloc(size) for _ in range(4)]
    for block in blocks:
        libc.memset(block, 1, size)
    for block in blocks:
        libc.free(block)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(*faults[1:])
"""

glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")


def faults_after_the_first_round(mode: str) -> list[int]:
    out = subprocess.run([sys.executable, "-c", ROUNDS, mode], capture_output=True, text=True, check=True)
    return [int(n) for n in out.stdout.split()]


@glibc
def test_freed_blocks_are_reused_without_faulting_them_in_again():
    pages = 4 * 12 * 2**20 // 4096
    assert min(faults_after_the_first_round("default")) > pages // 2  # the premise: glibc hands them back
    assert max(faults_after_the_first_round("keep")) < pages // 20


@glibc
def test_what_was_done_is_said_for_environment_json():
    assert allocator.retain_freed_memory().startswith("glibc, freed memory kept")
    assert allocator.retain_freed_memory() == allocator.retain_freed_memory()  # once per process
