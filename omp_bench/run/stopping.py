"""SIGINT and SIGTERM stop a run the same way in `omp-bench train` and in a sweep's worker.

The first signal raises `Stopped` where the run is: the step (or evaluation) in progress is discarded, and the
`finally` blocks on the way close the renderer and the progress bar. Writes that make the on-disk state whole (an
evaluation's line, its best and latest checkpoints) run `held()`: a signal arriving there waits for them to end,
so a checkpoint that was due is written. `recorded(run_dir)` writes `stopped` into status.json; the command then
exits with EXIT_STOPPED, and the same command again resumes from the latest checkpoint (train_run drops any
evaluation line logged after it, so every evaluation is done once).
"""
from __future__ import annotations

import contextlib
import signal
import time
from pathlib import Path
from typing import Iterator

EXIT_STOPPED = 130  # for SIGINT and SIGTERM alike (the shell's code for Ctrl-C)
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(BaseException):
    """SIGINT/SIGTERM as an exception, so the run's `finally` blocks run. A BaseException, like KeyboardInterrupt,
    so that no `except Exception` on the way (a checkpoint loader, say) mistakes it for a bug."""


_received: list[str] = []  # the signal that came: code that wraps the exception into another cannot hide it
_held = [0]  # depth of held() sections now running


def _handler(signum, frame):
    # later signals are ignored so that the cleanup (closing the renderer, writing status.json) completes
    for s in SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    _received.append(signal.Signals(signum).name)
    if not _held[0]:
        raise Stopped(_received[0])


def stop_on_signals() -> None:
    """From now on SIGINT and SIGTERM raise Stopped (main thread only). A SIGINT ignored by the parent (a job put
    in the background by a shell script) stays ignored, as Python itself leaves it."""
    for s in SIGNALS:
        if signal.getsignal(s) is not signal.SIG_IGN:
            signal.signal(s, _handler)


def received() -> str | None:
    """The name of the stop signal that came, if one did."""
    return _received[0] if _received else None


@contextlib.contextmanager
def held() -> Iterator[None]:
    """A stop signal arriving inside the block takes effect when the block ends, not half-way through it."""
    _held[0] += 1
    try:
        yield
    finally:
        _held[0] -= 1
    if _received and not _held[0]:
        raise Stopped(_received[0])


def stop_reason(exc: BaseException) -> str | None:
    """`exc` in words when it is a stop: Stopped, Ctrl-C, or any error raised while a stop signal unwound the run
    (an import half-done, say); None for a real error."""
    if isinstance(exc, Stopped):
        return str(exc)
    if isinstance(exc, KeyboardInterrupt):
        return "SIGINT"
    return received()


@contextlib.contextmanager
def recorded(run_dir: Path) -> Iterator[None]:
    """A stop inside the block is recorded as `stopped` in run_dir's status.json and goes on as Stopped."""
    try:
        yield
    except BaseException as exc:
        reason = stop_reason(exc)
        if reason is None:
            raise
        from omp_bench.core import rundir

        rundir.record_outcome(run_dir, state="stopped", error=f"stopped by {reason}", finished=time.time())
        if isinstance(exc, Stopped):
            raise
        raise Stopped(reason) from exc
