"""The callable a Slurm job array runs (imported only with `--executor slurm`, since it needs submitit).

A Checkpointable: when Slurm preempts the job or its time limit comes, submitit requeues the same call, and the
run resumes from its latest checkpoint (train.run does that), so long runs fit short partitions.
"""
from __future__ import annotations

import submitit

from omp_bench.run import worker


class RunJob(submitit.helpers.Checkpointable):
    def __call__(self, run_dir: str, tensorboard: bool = False) -> int:
        return worker.run_job(run_dir, tensorboard)
