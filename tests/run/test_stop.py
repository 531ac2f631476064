"""SIGTERM and SIGINT stop a direct `omp-bench train` as they stop a sweep's worker (run.stopping): `stopped` in
status.json, exit code 130, no traceback, and the same command resumes to the end with every evaluation once."""
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from omp_bench.core import rundir, store
from omp_bench.run import stopping
from omp_bench.sweep import executors

EPOCHS = 4  # room for two stops, each after a checkpoint the previous command did not have


def train_command(run_dir, dataset) -> list[str]:
    """A smoke run on the smoke demos, evaluated on one 10-step episode: about 2 s an epoch."""
    return [sys.executable, "-m", "omp_bench.cli", "train", "--method", "omp-dde", "--task",
            "metaworld-drawer-close", "--profile", "smoke", "--dataset", str(dataset), "--set",
            f"train.epochs={EPOCHS}", "--set", "eval.episodes=1", "--set", "env.episode_length=10", "--quiet",
            "--out", str(run_dir)]


def stop_after_a_new_checkpoint(run_dir, dataset, sig: signal.Signals) -> subprocess.CompletedProcess:
    """Start the train command, send `sig` once it runs on a checkpoint newer than the one it resumed from."""
    resumed_from = rundir.read_status(run_dir).get("checkpoint_epoch") or 0
    # the default SIGINT even when the test runner was started in the background (SIGINT ignored, and inherited)
    proc = subprocess.Popen(train_command(run_dir, dataset), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=executors.default_stop_signals)
    deadline = time.time() + 240
    while not ((s := rundir.read_status(run_dir)).get("state") == "running"
               and (s.get("checkpoint_epoch") or 0) > resumed_from):
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            pytest.fail(f"no new checkpoint to stop after (rc {proc.returncode}):\n{proc.communicate()}")
        time.sleep(0.05)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.slow
def test_sigterm_on_train_records_stopped_exits_130_and_the_same_command_resumes_to_the_end(tmp_path,
                                                                                             smoke_dataset):
    run_dir = tmp_path / "run"
    result = stop_after_a_new_checkpoint(run_dir, smoke_dataset, signal.SIGTERM)
    assert result.returncode == stopping.EXIT_STOPPED, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    assert result.stderr.strip().splitlines()[-1] == "stopped by SIGTERM; run the same command again to resume"
    status = rundir.read_status(run_dir)
    assert status["state"] == "stopped" and status["error"] == "stopped by SIGTERM", status
    assert status["checkpoint_epoch"] >= 1 and (run_dir / "checkpoints" / "latest.pt").exists()
    assert not list(run_dir.rglob("*.tmp")), "a temporary file was left behind"

    final = subprocess.run(train_command(run_dir, smoke_dataset), capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    assert rundir.read_status(run_dir)["state"] == "done"
    evals = store.read_jsonl(run_dir / "eval.jsonl")
    assert [r["epoch"] for r in evals] == list(range(EPOCHS + 1))  # every evaluation once, none lost
    assert [r["step"] for r in evals] == [5 * e for e in range(EPOCHS + 1)]  # smoke: 5 steps an epoch


@pytest.fixture
def stop_handlers():
    """run.stopping's handlers in this process for one test; pytest's own afterwards."""
    previous = {s: signal.getsignal(s) for s in stopping.SIGNALS}
    # Python's own SIGINT handler even when the test runner was started in the background, where SIGINT comes
    # ignored and stop_on_signals rightly leaves it so (the Popen tests use executors.default_stop_signals alike)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    stopping._received.clear()  # a stop an earlier in-process test received is not this test's
    stopping.stop_on_signals()
    yield
    for s, handler in previous.items():
        signal.signal(s, handler)
    stopping._received.clear()


@pytest.mark.parametrize("sig", stopping.SIGNALS, ids=lambda s: s.name)
def test_sigint_and_sigterm_alike_raise_stopped_and_later_signals_are_ignored(stop_handlers, sig):
    with pytest.raises(stopping.Stopped, match=sig.name):
        os.kill(os.getpid(), sig)
        time.sleep(1)  # the handler runs at the next bytecode
    os.kill(os.getpid(), signal.SIGINT)  # the cleanup that follows a stop is not cut short by a second one
    os.kill(os.getpid(), signal.SIGTERM)
    assert stopping.received() == sig.name


def test_a_stop_signal_inside_a_held_block_takes_effect_when_the_block_ends(stop_handlers):
    """A checkpoint being written when the signal comes is finished before the run stops."""
    finished = []
    with pytest.raises(stopping.Stopped, match="SIGTERM"):
        with stopping.held():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)  # the handler has run by now
            finished.append(True)
    assert finished == [True]


def test_an_error_raised_while_a_stop_unwinds_the_run_is_recorded_as_stopped(stop_handlers, tmp_path):
    """A signal that lands in code which turns it into another error (an import half-done) is still a stop."""
    with pytest.raises(stopping.Stopped, match="SIGINT"):
        with stopping.recorded(tmp_path):
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1)
            except stopping.Stopped:
                raise ImportError("partially initialised module")
    assert rundir.read_status(tmp_path)["state"] == "stopped"
    assert rundir.read_status(tmp_path)["error"] == "stopped by SIGINT"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["episodes (the CPU's)", "environments (a GPU's)"])
def test_evaluation_workers_leave_ctrl_c_to_the_main_process(kind):
    """A terminal's Ctrl-C reaches every process of its group: eval.workers' processes ignore SIGINT (the main
    process stops the run and closes them; each printed a KeyboardInterrupt traceback before), and the one
    environment AsyncVectorEnv builds in the main process, for its spaces, leaves the main process's handler."""
    from omp_bench.core.config import resolve
    from omp_bench.run import env_worker, episode_pool

    before = signal.getsignal(signal.SIGINT)
    pool = episode_pool.EpisodePool if kind.startswith("episodes") else env_worker.WorkerPool
    envs = pool(resolve("omp-dde", "metaworld-reach", 0, "smoke"), 1)
    try:
        assert signal.getsignal(signal.SIGINT) is before
        getattr(envs, "wait_ready", lambda: None)()  # an EpisodePool's workers start in the background
        status = Path(f"/proc/{envs.processes[0].pid}/status").read_text()
        ignored = int(re.search(r"SigIgn:\s*([0-9a-f]+)", status).group(1), 16)
        assert ignored & (1 << (signal.SIGINT - 1)), status
    finally:
        envs.close()
