"""Cluster tests: the sweep through a real Slurm (and a real Ray cluster reached by address).

They run under `make test-cluster`, which starts a one-node Slurm (.ci/slurm-one-node) and sets
OMP_BENCH_CLUSTER_TESTS=1; anywhere else (`make test`, a plain pytest) they are skipped.
"""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ENABLED = os.environ.get("OMP_BENCH_CLUSTER_TESTS") == "1"


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    for item in items:
        if here in Path(item.fspath).parents:
            item.add_marker(pytest.mark.cluster)
            if not ENABLED:
                item.add_marker(pytest.mark.skip(reason="cluster tests run under `make test-cluster`"))


@pytest.fixture(scope="session")
def slurm():
    """The running Slurm's partition (make test-cluster started it and exported SLURM_CONF)."""
    if not os.environ.get("SLURM_CONF") or shutil.which("sinfo") is None:
        pytest.skip("no Slurm cluster: run `make test-cluster`")
    out = subprocess.run(["sinfo", "-h", "-o", "%P %t"], capture_output=True, text=True, check=True).stdout
    assert "idle" in out or "mix" in out or "alloc" in out, out
    return out.split()[0].rstrip("*")


def omp_bench(*args, check=True, timeout=600, **kw) -> subprocess.CompletedProcess:
    """The real command line, in a fresh process (what a user types)."""
    proc = subprocess.run([sys.executable, "-m", "omp_bench.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, COLUMNS="200"), **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"omp-bench {' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stdout}\n"
                             f"{proc.stderr}")
    return proc


def poll(predicate, timeout: float, every: float = 1.0):
    """predicate()'s first true value, asked every `every` s; None once `timeout` s passed without one. The
    cluster tests wait for events (a run's state, a job's, a file) this way, never for a fixed time: the deadline
    is only there to end a wait that will never be met, so it is far beyond what a loaded machine needs."""
    deadline = time.time() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.time() >= deadline:
            return None
        time.sleep(every)


def wait_until(predicate, timeout: float, what: str, every: float = 1.0):
    """poll(), failing the test when the deadline passes."""
    value = poll(predicate, timeout, every)
    if not value:
        pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
    return value


def status_of(run_dir: Path) -> dict:
    try:
        return json.loads((Path(run_dir) / "status.json").read_text())
    except (OSError, ValueError):
        return {}


def eval_epochs(run_dir: Path) -> list[int]:
    lines = (Path(run_dir) / "eval.jsonl").read_text().splitlines()
    return [json.loads(line)["epoch"] for line in lines if line.strip()]
