"""What an executor gives back for each run it submitted: a handle, in the manner of submitit's Job.

A handle names its run folder and its job on the backend (a pid, a Slurm job id, a Ray task id) and answers

    done()        whether the run has ended
    exit_code()   the worker's exit code once it has; None while it runs, or when the job died without one
    running()     whether it runs now (started, not ended), for the live view
    cancel()      stop it gracefully: the worker records `stopped`; one still running after the grace is killed

The exit code is only returned, never read here: `omp_bench.run.worker.outcome` is the one place that turns it
into the run's state. One adapter per backend: a subprocess.Popen, a submitit Job, a Ray ObjectRef.
"""
from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path
from typing import Callable

STOP_GRACE_S = 30.0  # a stopped worker gets this long to write its status before it is killed


class RunHandle:
    grace_s = STOP_GRACE_S  # how long cancel() waits for the worker to record `stopped`

    def __init__(self, run_dir: Path, job_id: str):
        self.run_dir = Path(run_dir)
        self.job_id = job_id

    def done(self) -> bool:
        raise NotImplementedError

    def exit_code(self) -> int | None:
        raise NotImplementedError

    def running(self) -> bool:
        return not self.done()

    def cancel(self) -> None:
        cancel_all([self])

    def ask_to_stop(self) -> None:
        """The first half of cancel(): tell the worker to stop, without waiting."""
        raise NotImplementedError

    def kill(self) -> None:
        """The second half of cancel(), for a worker still running after the grace."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.run_dir}, job {self.job_id})"


def cancel_all(handles: list[RunHandle]) -> None:
    """Cancel many runs at once: every worker is asked first and all share one grace period, so stopping N runs
    takes at most one grace, not N of them."""
    for handle in handles:
        handle.ask_to_stop()
    live = list(handles)
    deadline = time.time() + max((h.grace_s for h in live), default=0.0)
    while live and time.time() < deadline:
        time.sleep(0.1)
        live = [h for h in live if not h.done()]
    for handle in live:
        handle.kill()


class ProcessHandle(RunHandle):
    """A worker process on this machine (the local executor). Its job id is its pid."""

    def __init__(self, run_dir: Path, proc: subprocess.Popen, gpu: str | None = None):
        super().__init__(run_dir, str(proc.pid))
        self.proc = proc
        self.gpu = gpu  # the GPU it was given, so the executor can spread the next runs over the others

    @property
    def pid(self) -> int:
        return self.proc.pid

    def done(self) -> bool:
        return self.proc.poll() is not None

    def exit_code(self) -> int | None:
        return self.proc.poll()

    def ask_to_stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # the worker's own session: this signal reaches it alone

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


class SubmititHandle(RunHandle):
    """A submitit Job: one task of a Slurm job array (or a local process under `--cluster local`).

    `still_queued(job_id)` is asked once the job has a result; None off Slurm. A result file alone is not the
    end: a job that requeued itself may have left one (submitit's in-job `scontrol requeue` can be killed by the
    requeue's own SIGTERM) and then runs again. The queue is asked, not submitit's cached sacct state, which can
    stay stale for a requeued job."""

    grace_s = 0.0  # scancel ends the job; Slurm's own KillWait is the worker's grace

    def __init__(self, run_dir: Path, job, still_queued: Callable[[str], bool] | None = None):
        super().__init__(run_dir, job.job_id)
        self.job = job
        self.still_queued = still_queued

    def done(self) -> bool:
        if not self.job.done():
            return False
        return self.still_queued is None or not self.still_queued(self.job_id)

    def exit_code(self) -> int | None:
        if not self.done():
            return None
        try:
            return self.job.result()
        except Exception:  # the job itself died (node failure, out of memory): the worker could not say
            return None

    def running(self) -> bool:
        return self.job.state in ("RUNNING", "COMPLETING")  # not a job still pending in the queue

    def ask_to_stop(self) -> None:
        self.job.cancel(check=False)

    def kill(self) -> None:
        pass  # scancel (ask_to_stop) already ends the job


class RayHandle(RunHandle):
    """A Ray task (omp_bench.sweep.executors._ray_task) running the worker as its child. Its job id is the
    task's ObjectRef id. A cancelled task stops its child, which records `stopped`."""

    def __init__(self, run_dir: Path, ref, ray):
        super().__init__(run_dir, ref.hex())
        self.ref = ref
        self.ray = ray

    def done(self) -> bool:
        ready, _ = self.ray.wait([self.ref], timeout=0)
        return bool(ready)

    def exit_code(self) -> int | None:
        if not self.done():
            return None
        try:
            return self.ray.get(self.ref)
        except Exception:  # the task died (its node, or a cancel)
            return None

    def ask_to_stop(self) -> None:
        self.ray.cancel(self.ref)  # KeyboardInterrupt in the task: it stops its worker

    def kill(self) -> None:
        self.ray.cancel(self.ref, force=True)
