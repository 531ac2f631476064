"""The device a run trains on: a run given a GPU never falls back to the CPU; `auto` says what it chose and why.
This machine has no CUDA (a CPU torch build), which is the broken-node case: CUDA asked for and not working."""
import pytest

from omp_bench.core import preflight, rundir
from omp_bench.core import stack as envinfo
from omp_bench.core.config import resolve
from omp_bench.core.errors import UserError
from omp_bench.run import worker


def test_which_gpus_a_process_was_given():
    assert preflight.gpus_given({}) is None
    assert preflight.gpus_given({"CUDA_VISIBLE_DEVICES": "2, 3"}) == ["2", "3"]
    for none in ("", "-1", "NoDevFiles"):  # the ways schedulers say "no GPU"
        assert preflight.gpus_given({"CUDA_VISIBLE_DEVICES": none}) == []


def test_auto_in_a_process_given_a_gpu_refuses_the_cpu_in_one_line(monkeypatch):
    """Fails on the code before the rule: `auto` resolved to cpu whatever the scheduler gave the process."""
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0")
    with pytest.raises(UserError) as exc:
        preflight.device("auto", "train.device")
    message = str(exc.value)
    assert len(message.splitlines()) == 1
    assert "CUDA_VISIBLE_DEVICES=0" in message and "does not fall back to the CPU" in message
    assert "built without CUDA" in message  # torch's own reason, here a CPU build
    assert preflight.device("cpu") == "cpu"  # a CPU run asked for by name is not refused
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    assert preflight.device("auto") == "cpu"
    with pytest.raises(UserError, match="^train.device 'cuda' asked for, but CUDA is not available here "
                                        r"\(torch .* is built without CUDA\)"):
        preflight.device("cuda", "train.device")


def test_a_worker_given_a_gpu_fails_its_run_rather_than_training_on_the_cpu(tmp_path, monkeypatch):
    cfg = resolve("mp1", "metaworld-reach", 0, "smoke")
    assert cfg.train.device == "auto"
    run_dir = tmp_path / "run"
    rundir.claim(run_dir, cfg.config_hash(), cfg.to_dict())
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3")
    assert worker.run_job(run_dir) == worker.EXIT_FAILED
    status = rundir.read_status(run_dir)
    assert status["state"] == "failed" and "does not fall back to the CPU" in status["error"]
    assert not (run_dir / "checkpoints").exists()


def test_auto_records_what_it_chose_and_why():
    record = envinfo.stack("cpu", requested="auto")
    assert record["device_requested"] == "auto"
    assert record["device_choice"].startswith("auto -> cpu: no CUDA here: torch ") and "without CUDA" in \
        record["device_choice"]
    assert "device_choice" not in envinfo.stack("cpu", requested="cpu")
