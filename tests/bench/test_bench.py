"""The interleaved timers, the latency floor, the du/dt comparison and `make gpu-check`'s script, on real (small)
networks."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from omp_bench.bench import derivatives, gpu_check, interleaved, latency


def test_rounds_rotate_so_no_configuration_always_runs_first():
    order = []
    calls = {name: (lambda name=name: order.append(name)) for name in "abc"}
    times = interleaved.time_interleaved(calls, rounds=3, warmup=0)
    assert order == list("abc" "bca" "cab")
    assert set(times) == {"wall", "cpu"} and all(len(v) == 3 for v in times["wall"].values())


def test_median_interval_contains_the_median_and_paired_ratio_cancels_drift():
    t = {"wall": {"ref": np.array([1.0, 2.0, 4.0, 8.0]), "x": np.array([1.5, 3.0, 6.0, 12.0])}}
    rows = {r.name: r for r in interleaved.summarise(t, "ref", clocks=("wall",))}
    assert rows["ref"].ratio == 1.0
    # the machine slowed 8x over the rounds; the paired ratio still says 1.5 exactly
    assert rows["x"].ratio == pytest.approx(1.5) and rows["x"].ratio_low == pytest.approx(1.5)
    assert rows["x"].low_s <= rows["x"].median_s <= rows["x"].high_s


def test_latency_floor_rows_for_every_method_and_clock():
    rows = latency.measure_floor_latency(["omp-dde", "dp3"], "metaworld-reach", "smoke", "cpu", rounds=5, warmup=1)
    assert [(r.method, r.clock) for r in rows] == [("omp-dde", "wall"), ("dp3", "wall"), ("omp-dde", "cpu"),
                                                   ("dp3", "cpu")]
    for r in rows:
        assert r.nfe == (10 if r.method == "dp3" else 1)
        assert r.encoder_ms > 0 and r.unet_forward_ms > 0 and r.call_low_ms <= r.call_ms <= r.call_high_ms
        assert r.overhead > 0.5  # a call cannot take half its own encoder + forwards


def test_latency_onnx_rows_time_onnxruntime_beside_torch_in_the_same_rounds():
    rows = latency.measure_floor_latency(["flowpolicy"], "metaworld-reach", "smoke", "cpu", rounds=5, warmup=1,
                                         onnx=True)
    assert [(r.runtime, r.clock) for r in rows] == [("torch", "wall"), ("onnxruntime", "wall"), ("torch", "cpu"),
                                                    ("onnxruntime", "cpu")]
    for torch_row, ort_row in (rows[:2], rows[2:]):
        assert torch_row.vs_torch is None and ort_row.call_ms > 0
        # the same floor (torch's encoder + forward) and a paired ratio to torch's call of the same rounds
        assert (ort_row.encoder_ms, ort_row.unet_forward_ms) == (torch_row.encoder_ms, torch_row.unet_forward_ms)
        assert ort_row.vs_torch_low <= ort_row.vs_torch <= ort_row.vs_torch_high and ort_row.vs_torch > 0


def test_derivative_comparison_times_all_three_forms_on_one_network():
    rows, goals = derivatives.compare_derivative_steps("metaworld-reach", "smoke", batch=4, points=32, rounds=3)
    assert {r.name for r in rows} == set(derivatives.CONFIGURATIONS)
    assert all(r.ratio == 1.0 for r in rows if r.name == derivatives.REFERENCE)
    assert all(r.median_s > 0 for r in rows)
    # each goal's ratio is paired within rounds, so it is the DDE-referenced ratios' quotient only approximately;
    # against DDE it is exactly the table's
    by_name = {(r.name, r.clock): r for r in rows}
    assert [(g.name, g.reference, g.at_most) for g in goals[:2]] == derivatives.GOALS
    for g in goals:
        assert g.low <= g.ratio <= g.high and g.met == (g.ratio <= g.at_most)
        if g.reference == derivatives.REFERENCE:
            assert g.ratio == by_name[(g.name, g.clock)].ratio
    md = derivatives.markdown({"device": "cpu"}, rows, goals)
    assert "| omp-jvp (forward JVP) / mp1 (double-backward JVP) | wall |" in md


def _summary(report: str) -> dict[str, tuple[str, str]]:
    """The report's summary table: row -> (result, value)."""
    cells = [line.strip("| ").split(" | ") for line in report.splitlines() if line.startswith("| ")]
    return {c[0]: (c[2], c[3]) for c in cells[1:] if len(c) == 4 and c[0] != "---"}


@pytest.mark.skipif(torch.cuda.is_available(), reason="the path of a machine without CUDA")
def test_gpu_check_without_cuda_says_so_runs_the_cpu_rows_each_in_its_process_and_exits_0(tmp_path):
    """Fails on the code before: it printed "no CUDA device" and wrote nothing; now the same checks run as CPU rows,
    each in a fresh process, and the report says they are CPU rows. The resume row kills a real training child and
    resumes its latest.pt; the EGL row renders a frame."""
    rows = "resume,egl-device"  # the others' row functions are tested in this process, below
    out = subprocess.run([sys.executable, "-m", "omp_bench.bench.gpu_check", "--out", str(tmp_path / "r.md"),
                          "--rows", rows], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("gpu-check: no CUDA (torch ") and "[CPU] resume: met" in out.stdout
    report = (tmp_path / "r.md").read_text()
    assert "**No CUDA here**" in report and "not GPU measurements" in report and "torch 2." in report
    summary = _summary(report)
    assert list(summary) == rows.split(",")
    assert summary["resume"][0] == "met" and "every tensor on the device" in summary["resume"][1]
    assert summary["egl-device"][0] == "met" and "frame rendered" in summary["egl-device"][1]
    assert "killed with SIGKILL" in report and "## How each row was obtained" in report


def test_gpu_check_exits_1_naming_the_rows_not_met_after_writing_the_report(tmp_path):
    """Fails on the code before: a row not met still exited 0, so a lab's first-contact script (or its CI) went on.
    The stand-in for a broken machine is a real one: a renderer that cannot start (MUJOCO_GL names no backend), so
    the EGL row's child crashes, which is that row's result."""
    out = subprocess.run([sys.executable, "-m", "omp_bench.bench.gpu_check", "--out", str(tmp_path / "r.md"),
                          "--rows", "egl-device"], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "no-such-backend"})
    assert out.returncode == 1, out.stdout + out.stderr
    assert out.stderr.strip().splitlines()[-1] == "gpu-check: 1 of 1 rows not met: egl-device"
    assert _summary((tmp_path / "r.md").read_text())["egl-device"][0] == "NOT MET"


def test_gpu_check_refuses_an_unknown_row_in_one_line(capsys):
    assert gpu_check.main(["--rows", "resume,nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("gpu-check: unknown row 'nope'; allowed: train-step:omp-jvp:fp32") and "\n" not in err


@pytest.mark.slow
def test_gpu_check_rows_in_this_process_on_the_cpu_at_the_smoke_size():
    o = gpu_check.Options("cpu", "smoke", steps=1, rounds=3, batch=4, points=32)
    latency_row = gpu_check.run_row_here("latency", o)
    assert latency_row.met is None and all(m in latency_row.value for m in gpu_check.METHODS)
    dudt = gpu_check.run_row_here("dudt-speed", o)
    assert dudt.met is None and "paired ratio" in dudt.details  # issue 16's goals are the paper network's
    step = gpu_check.run_row_here("train-step:omp-dde:bf16", o)
    assert step.met is True and "bf16 autocast" in step.how and "synthetic batch 4 x 32 points" in step.how
    disk = gpu_check.run_row_here("disk", o)
    assert disk.met is True and "latest.pt" in disk.value and "estimated (x" in disk.value
    syncs = gpu_check.run_row_here("host-syncs", o)
    counts = dict(part.rsplit(" ", 1) for part in syncs.value.removesuffix(" per step").split(", "))
    assert set(counts) == set(gpu_check.METHODS) and all(n.isdigit() for n in counts.values())
    assert syncs.met == (max(map(int, counts.values())) <= 1)


@pytest.mark.slow
def test_eval_workers_compares_two_workers_with_one_on_the_same_episodes(cli, tmp_path):
    """`bench eval-workers` on real Meta-World episodes: the three configurations timed, the ratios paired to one
    worker observing every step, and the per-episode results of all equal."""
    out = tmp_path / "eval_workers.md"
    res = cli("bench", "eval-workers", "--profile", "smoke", "--episodes", "2", "--length", "15", "--rounds", "1",
              "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    md = out.read_text()
    assert "same_per_episode_results: yes" in md
    rows = [line for line in md.splitlines() if line.startswith("| 1 worker") or line.startswith("| 2 workers")]
    assert [r.split("|")[1].strip() for r in rows] == ["1 worker, every step", "1 worker", "2 workers"]
    assert rows[0].split("|")[6].strip() == "1.00"  # the reference's ratio to itself


def test_dry_run_benchmark_times_the_plan_in_a_fresh_interpreter(cli, tmp_path):
    """`bench dry-run`: wall and CPU medians of real dry runs, what was planned, and the 2 s CPU goal's verdict."""
    out = tmp_path / "dry_run.md"
    res = cli("bench", "dry-run", "--suite", "smoke", "--methods", "omp-dde", "--seeds", "0,1", "--rounds", "1",
              "--out", str(out), timeout=300)
    assert res.returncode == 0, res.stderr
    md = out.read_text()
    assert "command: omp-bench run --suite smoke --methods omp-dde --seeds 0,1 --dry-run" in md
    assert "planned: 4 runs" in md
    cpu = next(line for line in md.splitlines() if line.startswith("| cpu |"))
    assert 0 < float(cpu.split("|")[2]) and ("< 2.0 s: met" in cpu or "NOT met" in cpu)


@pytest.mark.slow
def test_startup_times_a_worker_and_the_spaces_before_and_after_in_fresh_processes(cli, tmp_path):
    """`bench startup`: the two pairs, each configuration a fresh process that builds a real environment (or its
    spaces), each pair's ratio paired to its 'before'."""
    out = tmp_path / "startup.md"
    res = cli("bench", "startup", "--profile", "smoke", "--rounds", "1", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    rows = [line.split("|") for line in out.read_text().splitlines() if line.startswith("| worker") or
            line.startswith("| the vector env")]
    names = [(r[1].strip(), r[2].strip(), r[3].strip()) for r in rows]
    assert {n[1] for n in names} == {"worker, before (imports torch)", "worker", "spaces, before (a whole "
                                     "environment)", "spaces"} and {n[2] for n in names} == {"wall", "cpu"}
    assert all(float(r[4]) > 0 for r in rows)
    assert all(r[7].strip() == "1.00" for r in rows if "before" in r[2])  # each reference's ratio to itself


@pytest.mark.slow
def test_reeval_workers_times_the_whole_command_on_a_copy_of_the_run(cli, tmp_path, tiny_run):
    """`bench reeval-workers --run RUN`: both whole commands timed on copies (the run's folder gets no
    reeval-best.json), the per-episode results of both equal."""
    out = tmp_path / "reeval_workers.md"
    res = cli("bench", "reeval-workers", "--run", str(tiny_run), "--episodes", "3", "--rounds", "1", "--out",
              str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    md = out.read_text()
    assert "same_per_episode_results: yes" in md and "episode_length: 10" in md
    rows = [line.split("|") for line in md.splitlines() if line.startswith("| reeval --workers")]
    assert sorted((r[1].strip(), r[2].strip()) for r in rows) == [
        ("reeval --workers 1", "cpu"), ("reeval --workers 1", "wall"), ("reeval --workers 2", "cpu"),
        ("reeval --workers 2", "wall")]
    assert not list(tiny_run.glob("reeval-*"))
