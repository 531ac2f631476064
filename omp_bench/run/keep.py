"""What a run keeps on disk, and the end of a run (docs/protocol.md, "What a run keeps"; the sizes: core/budget.py).

While a run goes on, checkpoints/latest.pt holds everything a resume needs. The EMA policies kept for later (the
top-k, best.pt, the export) are stored at train.kept_precision, parameters only (the normalisers' statistics stay
float32), and best.pt is a hard link to the top-k entry of the best evaluation, so it costs nothing more.

The end of a run is a sequence of atomic steps, each safe to be killed after:

1. the export (the final EMA policy) is written, as a whole folder swapped into place;
2. the last evaluation's top-k entry, when it ranks, becomes a reference to the export (its weights are the same:
   no step is trained between the last evaluation and the export), and best.pt follows it when it is that entry
   (a run without evaluation: the final checkpoint's entry, and best.pt is always the last, a reference to the
   export);
3. latest.pt is replaced by the run's bookkeeping alone, marked finished (unless train.keep_resume_state);
4. status.json says done.

A kill before step 3 leaves the full latest.pt: the rerun resumes at the last epoch, trains nothing and finishes
again. After step 3 a rerun finds the finished mark and only records the run as done: nothing is retrained.
"""
from __future__ import annotations

import os
from pathlib import Path

from omp_bench.core import rundir, store

FINISHED = "finished"  # latest.pt of a finished run: its bookkeeping, no weights
POLICY_FILE = "policy_file"  # a checkpoint whose weights are another file of the run (path relative to it)


def kept_state(module, precision: str) -> dict:
    """module.state_dict() with its parameters at `precision` (buffers as they are: the normalisers' statistics
    scale every input). A tensor the precision cannot hold (beyond float16's range) stays float32."""
    import torch

    dtype = getattr(torch, precision)
    params = {name for name, _ in module.named_parameters()}
    out = {name: value.detach() for name, value in module.state_dict().items()}
    rounded = {name: value.to(dtype) for name, value in out.items()
               if name in params and value.is_floating_point() and value.dtype != dtype}
    if rounded:  # one read of the device for every tensor's check (this runs at each evaluation)
        finite = torch.stack([torch.isfinite(r).all() for r in rounded.values()]).tolist()
        out.update({name: r for (name, r), ok in zip(rounded.items(), finite) if ok})
    return out


def stored_precision(state: dict) -> str:
    """The precision most of a policy's values are stored at (recorded beside a re-evaluation's result)."""
    counts: dict[str, int] = {}
    for value in state.values():
        if value.is_floating_point():
            name = str(value.dtype).removeprefix("torch.")
            counts[name] = counts.get(name, 0) + value.numel()
    return max(counts, key=counts.get) if counts else "float32"


def keep_best(run_dir: Path, epoch: int, success: float, state: dict) -> None:
    """best.pt for this evaluation: its top-k entry when there is one, else its own file."""
    best, top = rundir.checkpoint_file(run_dir, "best"), rundir.top_checkpoint_file(run_dir, epoch)
    if top.exists():
        store.atomic_link(top, best)
    else:
        store.atomic_torch_save({"policy": state, "epoch": epoch, "success_rate": success}, best)


def policy_state(run_dir: Path, ck: dict) -> dict:
    """A kept checkpoint's policy weights: its own, or those of the file it refers to (the export)."""
    if POLICY_FILE not in ck:
        return ck["policy"]
    from safetensors.torch import load_file

    path = Path(run_dir) / ck[POLICY_FILE]
    if not path.exists():
        from omp_bench.core.errors import UserError

        raise UserError(f"run folder {run_dir}: a checkpoint refers to {ck[POLICY_FILE]}, which is missing")
    return load_file(str(path))


def export_reference() -> str:
    return f"{rundir.EXPORT}/{rundir.EXPORT_WEIGHTS}"


def is_finished(run_dir: Path) -> bool:
    """Whether latest.pt is a finished run's (read through a memory map: a running run's is 4 GB at the paper size;
    any file torch cannot map is left to the loader, whose error names it)."""
    import torch

    latest = rundir.checkpoint_file(run_dir, "last")
    if not latest.exists():
        return False
    try:
        ck = torch.load(latest, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        return False
    return isinstance(ck, dict) and ck.get(FINISHED) is True


def finish(run_dir: Path, final_policy, cfg, bookkeeping: dict) -> None:
    """Steps 1-3 of the end of a run (the module's docstring); the caller writes status.json (step 4).
    `bookkeeping`: epoch, step, last_eval, best_success."""
    run_dir = Path(run_dir)
    final_policy.export(rundir.export_dir(run_dir), cfg.to_dict(), kept_state(final_policy, cfg.train.kept_precision))
    # the policy last kept: the last evaluation's, or, without evaluation, the final checkpoint's (run/train.py)
    last_kept = bookkeeping["last_eval"] if cfg.eval.enabled else bookkeeping["epoch"]
    top = rundir.top_checkpoint_file(run_dir, last_kept)
    best = rundir.checkpoint_file(run_dir, "best")
    if top.exists():
        was_best = best.exists() and os.path.samefile(best, top)
        success = {int(r["epoch"]): r["success_rate"] for r in rundir.evaluations(run_dir)}.get(last_kept)
        store.atomic_torch_save({POLICY_FILE: export_reference(), "epoch": last_kept, "success_rate": success}, top)
        if was_best:
            store.atomic_link(top, best)
    if not cfg.eval.enabled:  # no score to choose by: best is the last (docs/protocol.md)
        if top.exists():
            store.atomic_link(top, best)
        else:
            store.atomic_torch_save({POLICY_FILE: export_reference(), "epoch": last_kept, "success_rate": None},
                                    best)
    if not cfg.train.keep_resume_state:
        store.atomic_torch_save({FINISHED: True, POLICY_FILE: export_reference(), **bookkeeping},
                                rundir.checkpoint_file(run_dir, "last"))
