"""Expert-demo generation on N processes against the serial build: one task's dataset generated from scratch by
both in interleaved rounds, each into a fresh folder, with the check that every build has the same content hash
(data/zarr_io.content_hash). CPU time includes the worker processes' (they are joined before a build returns)."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from omp_bench.bench import interleaved
from omp_bench.data import demos
from omp_bench.data.zarr_io import content_hash


def label(workers: int) -> str:
    return "serial" if workers == 1 else f"{workers} processes"


def compare_demo_build(settings: demos.DemoSettings, workers: int, rounds: int
                       ) -> tuple[list[interleaved.InterleavedTiming], set[str]]:
    """(timings with each one's paired ratio to the serial build, the content hashes of every build)."""
    hashes: set[str] = set()
    scratch = Path(tempfile.mkdtemp(prefix="omp-bench-demo-build-"))

    def build(w: int):
        def call():
            out = scratch / f"{label(w)}.zarr"
            shutil.rmtree(out, ignore_errors=True)
            demos.generate(settings, out, workers=w)
            hashes.add(content_hash(out))
        return call

    demos.Recorder(settings).close()  # the simulator's imports and first model load: neither build's cost
    try:
        times = interleaved.time_interleaved({label(w): build(w) for w in (1, workers)}, rounds, warmup=0,
                                             cpu_clock=interleaved.with_children)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return interleaved.summarise(times, reference=label(1)), hashes
