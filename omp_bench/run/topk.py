"""The top-k checkpoints of a run (`train.keep_top_k`): the EMA policy of each of its k best evaluations, so the
top-k score can be re-measured on fresh seeds (`omp-bench reeval --checkpoint top5`) instead of being read off the
very samples it was selected on. A run without evaluation (eval.enabled false) keeps its latest k checkpoints'
EMA policies here instead: nothing ranks them but their epoch.

Ranking: evaluation success, then the later epoch on ties. The files are the state (checkpoints/top/epoch<e>.pt,
each written atomically) and the run's eval.jsonl holds their success, so a killed run that resumes (and repeats
the evaluations logged after its last checkpoint) rebuilds the same set: nothing is kept in a separate index."""
from __future__ import annotations

from pathlib import Path

from omp_bench.core import rundir, store


def ranked(run_dir: Path) -> list[tuple[float, int]]:
    """(success, epoch) of every top-k checkpoint on disk, best first; a file without an evaluation line (written
    after the last checkpoint of a killed attempt, about to be redone) ranks last."""
    logged = {int(r["epoch"]): float(r["success_rate"]) for r in rundir.evaluations(run_dir)}
    return sorted(((logged.get(e, -1.0), e) for e in rundir.top_checkpoints(run_dir)), reverse=True)


def offer(run_dir: Path, k: int, epoch: int, success: float | None, policy_state: dict) -> bool:
    """Keep this evaluation's EMA policy if it ranks in the top k (after its eval.jsonl line is written);
    drop the checkpoints it pushes out. Returns whether it was kept. `success` None: a run without evaluation
    (eval.enabled false), whose entries all rank as unevaluated, so the latest k are kept."""
    if k <= 0:
        return False
    rank = (-1.0 if success is None else success, epoch)
    others = [(s, e) for s, e in ranked(run_dir) if e != epoch]
    if len(others) >= k and rank < others[k - 1]:
        return False
    store.atomic_torch_save({"policy": policy_state, "epoch": epoch, "success_rate": success},
                            rundir.top_checkpoint_file(run_dir, epoch))
    for _, e in sorted(others + [rank], reverse=True)[k:]:
        rundir.top_checkpoint_file(run_dir, e).unlink(missing_ok=True)
    return True
