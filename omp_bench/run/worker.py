"""One sweep run in its own process: `python -m omp_bench.worker RUN_DIR [--logger NAME ...]`.

The resolved config is read from RUN_DIR/config.yaml (written by the sweep), so a worker needs nothing but the
folder: the same entry point serves the local pool, a Slurm job and a Ray task. The run resumes from its latest
checkpoint (train_run does that). Its outcome lands in status.json: `done`; `failed` with the error (and the
traceback in error.log); `stopped` after SIGINT/SIGTERM. A lock on the folder keeps two workers (say, a requeued
Slurm job and a rerun sweep) from writing the same run.

Exit codes: 0 done, 1 failed, 75 busy (another worker holds the folder), 130 stopped. `outcome` is the one place
that reads them (and a worker's death without one) back into the run's state.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import time
import traceback
from pathlib import Path

from omp_bench.core import rundir, store
from omp_bench.run import loggers as trackers
from omp_bench.run import stopping

EXIT_DONE, EXIT_FAILED, EXIT_BUSY, EXIT_STOPPED = 0, 1, 75, stopping.EXIT_STOPPED
FINAL_STATES = ("done", "failed", "stopped")


def describe_exit(code: int | None) -> str:
    """A worker's end in words, for a status.json the worker itself could not write."""
    if code is None:
        return "the job ended without a result (its node or process died)"
    if code < 0:
        return f"worker killed by {signal.Signals(-code).name}"
    return f"worker exited with code {code}"


def outcome(run_dir: Path, code: int | None, stopping: bool = False) -> str:
    """A run's final state once its worker ended with `code` (None: no code came back): done, failed, stopped,
    or busy (another worker holds the folder, and this one left it alone). A worker that died without saying
    (kill -9, out of memory) is recorded here: as failed, or as stopped when the sweep itself was stopping it."""
    if code == EXIT_BUSY:
        return "busy"
    status = rundir.read_status(run_dir)
    if status.get("state") in FINAL_STATES:
        return status["state"]
    state = "stopped" if stopping else "failed"
    rundir.record_outcome(run_dir, state=state, error=describe_exit(code), finished=time.time())
    return state


def scheduler_fields() -> dict:
    """What the scheduler gave this worker, for status.json: the GPUs it may use, and under Slurm the job (array
    task) and how often it was requeued (SLURM_RESTART_COUNT is unset on the first start)."""
    env = os.environ
    fields = {"gpus": env.get("CUDA_VISIBLE_DEVICES")}
    if "SLURM_JOB_ID" in env:
        array = env.get("SLURM_ARRAY_JOB_ID")
        fields["slurm_job"] = f"{array}_{env['SLURM_ARRAY_TASK_ID']}" if array else env["SLURM_JOB_ID"]
        fields["restarts"] = int(env.get("SLURM_RESTART_COUNT") or 0)
    return fields


def run_job(run_dir: str | Path, loggers: tuple[str, ...] | bool = ()) -> int:
    """Train the run in RUN_DIR in this process and record its outcome; returns the exit code. `loggers`: the
    --logger names (True, from a job submitted before there were several: TensorBoard)."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # train_run then renders on the run's own GPU (envs.egl_device)
    run_dir = Path(run_dir)
    lock = rundir.try_lock(run_dir)
    if lock is None:
        return EXIT_BUSY
    try:
        with stopping.recorded(run_dir):  # a stop before train_run began, too (its imports take seconds)
            start_epoch = rundir.read_status(run_dir).get("epoch") or 0  # for the ETA: epochs done before this one
            rundir.write_status(run_dir, state="running", pid=os.getpid(), host=socket.gethostname(),
                                started=time.time(), start_epoch=start_epoch, error=None, finished=None,
                                **scheduler_fields())
            import torch

            torch.set_num_threads(1)  # until train_run applies the cores given (core/cores.py) or train.threads
            from omp_bench.run import train

            cfg = rundir.read_config(run_dir)
            with trackers.opened(logger_names(loggers), run_dir) as on_event:
                train.train_run(cfg, run_dir, show_progress=True, on_event=on_event)  # plain lines in a log
        return EXIT_DONE
    except stopping.Stopped:
        return EXIT_STOPPED
    except Exception as exc:  # a failed run is recorded, never fatal to the sweep
        status = rundir.read_status(run_dir)
        if status.get("state") == "failed" and status.get("error"):  # train_run recorded it (a NaN step, say)
            error = status["error"]
        else:
            error = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
        rundir.record_outcome(run_dir, state="failed", error=error, finished=time.time())
        with contextlib.suppress(OSError):  # on a full disk (the error itself, say) these stay unwritten
            store.atomic_write_text(rundir.error_log(run_dir), traceback.format_exc())
        with contextlib.suppress(OSError):
            print(f"{traceback.format_exc()}run failed: {error}", flush=True)  # the job's log
        return EXIT_FAILED
    finally:
        lock.close()


def logger_names(loggers: tuple[str, ...] | list[str] | bool) -> list[str]:
    if isinstance(loggers, bool):
        return ["tensorboard"] if loggers else []
    return list(loggers)


def parse_args(argv: list[str] | None = None) -> tuple[str, tuple[str, ...]]:
    """RUN_DIR and the --logger names (--tensorboard, from before there were several: --logger tensorboard)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m omp_bench.run.worker")
    parser.add_argument("run_dir")
    parser.add_argument("--logger", action="append", default=[], help="tensorboard or wandb (repeatable)")
    parser.add_argument("--tensorboard", action="store_true", help="--logger tensorboard")
    args = parser.parse_args(argv)  # bad arguments: its usage line and exit code 2
    return args.run_dir, tuple(args.logger + ["tensorboard"] * args.tensorboard)


def main(argv: list[str] | None = None) -> int:
    run_dir, loggers = parse_args(argv)
    stopping.stop_on_signals()
    return run_job(run_dir, loggers)


if __name__ == "__main__":
    sys.exit(main())
