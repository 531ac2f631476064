"""The callable a Slurm job array runs (imported only with `--executor slurm`, since it needs submitit).

A Checkpointable: when Slurm preempts the job or its time limit comes, submitit requeues the same call, and the
run resumes from its latest checkpoint (train_run does that), so long runs fit short partitions. An external
`scontrol requeue` (or a preemption without a signal) kills the job instead; the requeued call resumes the same
way, from the checkpoint the run last wrote.
"""
from __future__ import annotations

import os
import time

import submitit

from omp_bench.core import cores, rundir
from omp_bench.data.demos import READ_ONLY_ENV
from omp_bench.run import worker


class RunJob(submitit.helpers.Checkpointable):
    def __call__(self, run_dir: str, loggers: tuple[str, ...] | bool = ()) -> int:  # bool: a job from before
        os.environ[READ_ONLY_ENV] = "1"  # the sweep made the demos before it submitted
        os.environ.setdefault("OMP_NUM_THREADS", "1")  # for what the run starts; its own threads follow:
        os.environ.setdefault(cores.CORES_ENV, os.environ.get("SLURM_CPUS_PER_TASK") or str(cores.machine()))  # --cpus
        return worker.run_job(run_dir, loggers)

    def checkpoint(self, run_dir: str, loggers: tuple[str, ...] | bool = ()):
        """submitit's USR2 (time limit coming, or preemption): the run's own checkpoints are on disk already, so
        only say so in its status, then let submitit requeue this same call (None: do not requeue)."""
        status = rundir.read_status(run_dir)
        if status.get("state") == "done":  # the signal came as a finished run was exiting: nothing to resume
            return None
        epoch = status.get("epoch")
        rundir.write_status(run_dir, state="stopped", finished=time.time(),
                           error=f"requeued by Slurm (time limit or preemption) at epoch {epoch}; resumes")
        return super().checkpoint(run_dir, loggers)
