"""The whole `omp-bench reeval --run RUN --episodes E --workers N` command against `--workers 1`, each a fresh
process as a user types it (imports, policy, environments and their start-up, the episodes), timed in interleaved
rounds: wall, and the command's CPU with its workers' (the kernel's accounting of children). Each configuration
re-evaluates its own copy of the run (reeval writes reeval-best.json into the folder; the user's is left alone),
and the two copies' per-episode results are compared. Without --run a smoke run is trained first."""
from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

from omp_bench.bench import interleaved
from omp_bench.core import rundir
from omp_bench.core.imports import own_module_command

SMOKE = ["--method", "omp-dde", "--task", "metaworld-reach", "--profile", "smoke", "--device", "cpu"]


def label(workers: int) -> str:
    return f"reeval --workers {workers}"


def train_smoke_run(out: Path) -> Path:
    res = subprocess.run([*own_module_command("omp_bench.cli"), "train", *SMOKE, "--out", str(out)],
                         capture_output=True, text=True, timeout=3600)
    if res.returncode != 0:
        raise RuntimeError(f"training the smoke run failed: {(res.stderr.strip().splitlines() or ['?'])[-1]}")
    return out


def compare_reeval_workers(run: Path | None, episodes: int, workers: int, rounds: int,
                           warmup: int = 0) -> tuple[list[interleaved.InterleavedTiming], bool, dict]:
    """(timings with the paired ratio to one worker, whether the per-episode results agree, the run's facts)."""
    with tempfile.TemporaryDirectory() as tmp:
        source = train_smoke_run(Path(tmp) / "trained") if run is None else Path(run)
        cfg = rundir.read_config(source)
        copies, cmds = {}, {}
        for n in (1, workers):
            copies[n] = Path(tmp) / f"run-{n}"
            shutil.copytree(source, copies[n], ignore=shutil.ignore_patterns("reeval-*"))
            cmds[label(n)] = [*own_module_command("omp_bench.cli"), "reeval", "--run", str(copies[n]),
                              "--episodes", str(episodes), "--workers", str(n)]
        times = interleaved.time_commands(cmds, rounds, warmup=warmup)
        per_episode = [json.loads(rundir.reeval_file(copies[n], "best").read_text())["per_episode"]
                       for n in (1, workers)]
    facts = {"run": "a smoke run trained here" if run is None else str(run), "task": cfg.task,
             "method": cfg.method, "episode_length": cfg.env.episode_length}
    return interleaved.summarise(times, reference=label(1)), per_episode[0] == per_episode[1], facts
