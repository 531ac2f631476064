import pytest
import torch

from omp_bench.bench import profiling


def test_saved_tensor_counter_sees_a_known_allocation():
    counter = profiling.SavedTensorCounter()
    w = torch.randn(1000, 1000, requires_grad=True)  # 4 MB, saved by the multiplication
    x = torch.randn(1000, 1000)
    with counter.hooks():
        (w * x).sum()
    # w * x saves x (4 MB) for w's gradient; x needs no gradient, so w is not saved
    assert counter.bytes == 4_000_000
    with counter.hooks():
        (w * x).sum()  # the same storage again is not counted twice
    assert counter.bytes == 4_000_000


def test_rss_probe_sees_a_known_allocation_within_its_window():
    profiling.reset_rss_peak()
    before = profiling.current_rss_bytes()
    big = torch.ones(64 * 2**20 // 4)  # 64 MiB, touched
    assert profiling.rss_peak_bytes() - before >= 60 * 2**20
    del big
    profiling.reset_rss_peak()  # a new window no longer sees the freed allocation
    assert profiling.rss_peak_bytes() - profiling.current_rss_bytes() < 16 * 2**20


def test_latency_timer_synchronises_around_every_call(monkeypatch):
    events = []
    monkeypatch.setattr(profiling, "sync", lambda device: events.append("sync"))
    times = profiling.time_calls(lambda: events.append("call"), "cuda", calls=3, warmup=1)
    assert len(times) == 3
    assert events == ["call"] + ["sync", "call", "sync"] * 3


def test_profilers_time_and_measure_the_training_step(monkeypatch, tmp_path):
    """Both profilers run run/step.py's train_step with training's scheduler, EMA and clip, not a step of their own."""
    from omp_bench.run import step as step_mod

    calls = []

    def recording_step(policy, batch, optimizer, scheduler=None, ema=None, grad_clip=None, step=None, amp=False):
        calls.append((scheduler is not None, ema is not None, grad_clip))
        return step_mod.train_step(policy, batch, optimizer, scheduler, ema, grad_clip, step, amp=amp)

    monkeypatch.setattr(profiling, "train_step", recording_step)
    clipped = tmp_path / "smoke-clipped.yaml"
    clipped.write_text("extends: smoke\ntrain: {grad_clip: 0.5}\n")
    profiling.measure_train_step("mp1", "metaworld-reach", str(clipped), "unfold", batch=2, points=32, steps=1)
    mem = profiling.measure_step_memory("omp-dde", "metaworld-reach", 4, 32, 2, str(clipped), "cpu")
    # with the profile's clip: the train-step profiler's warm-up, timed and FLOP-counted steps, the memory
    # profiler's warm-up and measured one
    assert calls == [(True, True, 0.5)] * 5
    assert mem.saved_for_backward_mb > 0
    # held between steps: weights, gradients, AdamW's two moments and one EMA copy (the normalisers' few numbers)
    copy_mb = mem.params_m * 1e6 * 4 / 2**20
    assert mem.held_mb == pytest.approx(5 * copy_mb, rel=1e-3), (mem.held_mb, copy_mb)


def test_the_memory_profiler_measures_the_step_under_train_amp():
    """Fails on the code before: the profiler's step ignored train.amp, so a bf16 configuration was measured (and
    reported) as float32. Under bf16 autocast the forward saves bf16 activations for backward: fewer bytes
    (here 5.1 against 5.9 MB; the weights' bf16 copies and GroupNorm's float32 keep it from halving)."""
    sizes = ("omp-jvp", "metaworld-reach", 4, 64, 4, "smoke", "cpu")
    fp32 = profiling.measure_step_memory(*sizes)
    bf16 = profiling.measure_step_memory(*sizes, overrides={"train": {"amp": True}})
    assert (fp32.amp, bf16.amp) == (False, True)
    assert bf16.saved_for_backward_mb < 0.95 * fp32.saved_for_backward_mb  # equal when amp was ignored
