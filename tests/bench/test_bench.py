"""The interleaved timers, the latency floor, the du/dt comparison and `make gpu-check`'s script, on real (small)
networks."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from omp_bench.bench import derivatives, interleaved, latency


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


@pytest.mark.skipif(torch.cuda.is_available(), reason="says so only without CUDA")
def test_gpu_check_without_cuda_says_so_and_exits_0(tmp_path):
    out = subprocess.run([sys.executable, "-m", "omp_bench.bench.gpu_check", "--out", str(tmp_path / "r.md")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "no CUDA device" in out.stdout and not (tmp_path / "r.md").exists()


@pytest.mark.slow
def test_gpu_check_report_on_the_cpu_at_the_smoke_size(tmp_path):
    from omp_bench.bench import gpu_check

    out = tmp_path / "gpu_check.md"
    assert gpu_check.main(["--device", "cpu", "--profile", "smoke", "--steps", "1", "--rounds", "3", "--batch", "4",
                           "--points", "32", "--out", str(out)]) == 0
    text = out.read_text()
    for section in ("Training steps", "Training memory", "Latency", "du/dt"):
        assert section in text
    for method in gpu_check.METHODS:
        assert method in text


@pytest.mark.slow
def test_eval_workers_compares_two_workers_with_one_on_the_same_episodes(cli, tmp_path):
    """`bench eval-workers` on real Meta-World episodes: both configurations timed, the ratio paired to one
    worker, and the per-episode results of the vector env equal to one environment's."""
    out = tmp_path / "eval_workers.md"
    res = cli("bench", "eval-workers", "--profile", "smoke", "--episodes", "2", "--length", "15", "--rounds", "1",
              "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    md = out.read_text()
    assert "same_per_episode_results: yes" in md
    rows = [line for line in md.splitlines() if line.startswith("| 1 worker") or line.startswith("| 2 workers")]
    assert len(rows) == 2 and rows[0].split("|")[6].strip() == "1.00"  # the reference's ratio to itself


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
