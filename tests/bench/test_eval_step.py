"""`bench eval-step` (where an evaluation decision's time goes) and bench/step_rate.py (a training step's FLOPs,
the matmul rate, the per-op profile)."""
import pytest
import torch

from omp_bench.bench import eval_step, step_rate


def test_a_stage_nested_in_another_counts_once(monkeypatch):
    """On a clock that the stages themselves advance (a real clock made this test flaky under load: a preemption
    inside outer's own code outweighed its three inner calls): each stage gets exactly its own time."""
    now = [0.0]

    class Clock:  # stands in for the time module eval_step reads, wall and CPU alike
        perf_counter = process_time = staticmethod(lambda: now[0])

    def advance(seconds):
        now[0] += seconds

    monkeypatch.setattr(eval_step, "time", Clock)
    clock = eval_step.StageClock()
    inner = clock.timed(lambda: advance(1.0), "inner")
    outer = clock.timed(lambda: [advance(0.25) or inner() for _ in range(3)], "outer")
    outside = clock.timed(lambda: advance(0.5) or outer(), "outside")
    outside()
    assert dict(clock.calls) == {"inner": 3, "outer": 1, "outside": 1}
    assert dict(clock.wall) == dict(clock.cpu) == {"inner": 3.0, "outer": 0.75, "outside": 0.5}
    assert sum(clock.wall.values()) == now[0]  # the exclusive times add up to the whole


def test_patch_everywhere_reaches_modules_that_imported_the_function_and_restores_them():
    from omp_bench.envs import metaworld, pointcloud

    clock, original = eval_step.StageClock(), pointcloud.make_cloud
    with clock.patch_everywhere(original, "crop"):
        assert metaworld.make_cloud is pointcloud.make_cloud is not original
    assert metaworld.make_cloud is pointcloud.make_cloud is original


def test_flops_of_a_linear_layer_forward_and_backward():
    layer = torch.nn.Linear(8, 4, bias=False)
    x = torch.rand(2, 8, requires_grad=True)
    total, by_op = step_rate.count_flops(lambda: layer(x).sum().backward())
    assert total == 3 * 2 * 2 * 8 * 4  # forward, and the gradients of input and weight: 2 m n k each
    assert set(by_op) == {"aten::mm"}
    ops = step_rate.top_ops(lambda: layer(x).sum().backward(), by_op)
    assert ops and all(0 < o.share <= 1 for o in ops) and sum(o.share for o in ops) <= 1 + 1e-9
    assert any(o.op == "aten::mm" and o.gflops_per_s is not None for o in ops)


def test_matmul_rate_is_measured():
    assert step_rate.matmul_gflops(n=128, repeats=3) > 0


@pytest.mark.slow
def test_eval_step_times_every_piece_of_real_episodes_and_compares_fps_variants(cli, tmp_path):
    out = tmp_path / "eval_step.md"
    res = cli("bench", "eval-step", "--profile", "smoke", "--episodes", "1", "--length", "9", "--fps-rounds", "1",
              "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    md = out.read_text()
    for stage in ("policy (predict_action)", "physics (mj_step)", "render: mjr_render", "read-back: mjr_readPixels",
                  "crop: mask", "farthest point sampling", "back-projection"):
        assert f"| {stage} |" in md
    decision = next(line for line in md.splitlines() if line.startswith("| policy (predict_action) |"))
    assert decision.split("|")[2].strip() == "1.00"  # one policy call a decision
    for variant in ("fpsample fps_sampling (the reference)", "omp_bench.envs.fps (today, numba)"):
        row = next(line for line in md.splitlines() if line.startswith(f"| {variant} | wall"))
        same = row.split("|")[-2].strip()
        assert same.split("/")[0] == same.split("/")[1] != "0"  # the reference's indices on every cloud
    assert "The bare physics step (mj_step" in md
