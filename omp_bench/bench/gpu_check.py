"""`make gpu-check`: on a machine with CUDA, a few paper-profile training steps per method (float32 and bf16
autocast), both profilers (training memory: peak allocated and reserved; latency: synchronised, against its
floor) and the du/dt comparison, written to one report. Without CUDA it says so and exits 0.

    python -m omp_bench.bench.gpu_check [--out results/bench/gpu_check.md] [--device cpu --profile smoke]

`--device cpu` runs the same code on the CPU (the tests do, at the smoke size), so the CUDA path is the one tested.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

METHODS = ("omp-jvp", "omp-dde", "mp1", "flowpolicy", "dp3")
TASK = "metaworld-reach"


@dataclass
class StepCheck:
    method: str
    amp: bool
    steps: int
    loss_first: float
    loss_last: float
    seconds_per_step: float  # synchronised, after one warm-up step
    peak_allocated_mb: float | None
    peak_reserved_mb: float | None


def train_steps(method: str, profile: str, device: str, steps: int, amp: bool, batch: int | None = None,
                points: int | None = None) -> StepCheck:
    """`steps` training steps of the profile's network on a synthetic batch, with the run's own step."""
    import torch

    from omp_bench.bench.profiling import build, sync, synthetic_batch
    from omp_bench.core.config import resolve
    from omp_bench.run.step import optimisation, train_step

    cfg = resolve(method, TASK, 0, profile, {"train": {"amp": amp}})
    policy = build(cfg, device)
    b = synthetic_batch(cfg, batch or cfg.train.batch_size, points or cfg.env.points, device)
    optimizer, scheduler, ema = optimisation(cfg, policy, total_steps=10**6)
    cuda = device.startswith("cuda")

    def one():
        return train_step(policy, b, optimizer, scheduler, ema, cfg.train.grad_clip, amp=cfg.train.amp)["loss"]

    first = one()  # warm-up: allocates gradients and optimiser state
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    sync(device)
    t0 = time.perf_counter()
    losses = [one() for _ in range(steps)]
    sync(device)
    seconds = (time.perf_counter() - t0) / steps
    peak_a = torch.cuda.max_memory_allocated(device) / 2**20 if cuda else None
    peak_r = torch.cuda.max_memory_reserved(device) / 2**20 if cuda else None
    del policy, optimizer, ema
    if cuda:
        torch.cuda.empty_cache()
    return StepCheck(method, amp, steps, first, losses[-1], seconds, peak_a, peak_r)


def report(device: str, profile: str, steps: int, rounds: int, batch: int | None = None,
           points: int | None = None) -> str:
    from omp_bench.bench import derivatives, latency, profiling
    from omp_bench.core import stack as envinfo

    head = profiling.header(device)
    head.update(profile=profile, task=TASK, versions=", ".join(f"{k} {v}" for k, v in envinfo.versions().items()
                                                               if k in ("python", "torch", "omp-bench")))
    parts = [f"# gpu-check ({envinfo.device_name(device)})\n"]
    rows = [asdict(train_steps(m, profile, device, steps, amp, batch, points)) for m in METHODS
            for amp in (False, True)]
    parts += ["## Training steps (synthetic batch; the run's own train_step)\n",
              profiling.markdown(head, rows, [("method", "method"), ("amp", "bf16 autocast"),
                                              ("seconds_per_step", "s / step"), ("loss_first", "first loss"),
                                              ("loss_last", "last loss"), ("peak_allocated_mb", "peak allocated (MB)"),
                                              ("peak_reserved_mb", "peak reserved (MB)")])]
    memory = [asdict(profiling.memory_in_subprocess(m, TASK, 4, points or 512, batch or 128, profile, device))
              for m in ("omp-jvp", "omp-dde", "mp1")]
    parts += ["## Training memory (one step per configuration, each in a fresh process)\n",
              profiling.markdown(head, memory, [("method", "method"), ("params_m", "params (M)"),
                                                ("saved_for_backward_mb", "saved for backward (MB)"),
                                                ("peak_allocated_mb", "peak allocated (MB)"),
                                                ("peak_reserved_mb", "peak reserved (MB)"),
                                                ("peak_rss_above_baseline_mb", "peak RSS above baseline (MB)"),
                                                ("step_seconds", "step (s)")])]
    lat = latency.measure_floor_latency(list(METHODS), TASK, profile, device, rounds=rounds, warmup=3)
    parts += ["## Latency at batch 1 against its floor\n",
              profiling.markdown(head, [asdict(r) for r in lat], latency.COLUMNS)]
    der, goals = derivatives.compare_derivative_steps(TASK, profile, batch or 16, points or 512,
                                                      max(2, rounds // 10), device)
    parts += ["## du/dt: training steps on one network, interleaved\n", derivatives.markdown(head, der, goals)]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("results/bench/gpu_check.md"))
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu (the same code, e.g. at smoke size)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--steps", type=int, default=3, help="timed training steps per method and precision")
    p.add_argument("--rounds", type=int, default=50, help="interleaved latency rounds")
    p.add_argument("--batch", type=int, default=None, help="training batch (default: the profile's)")
    p.add_argument("--points", type=int, default=None, help="points per cloud (default: the profile's)")
    a = p.parse_args(argv)
    import torch

    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"gpu-check: no CUDA device here (torch {torch.__version__}, torch.cuda.is_available() is False); "
              "nothing measured. Run it on a GPU machine.")
        return 0
    torch.set_num_threads(1)
    from omp_bench.core.store import atomic_write_text

    text = report(a.device, a.profile, a.steps, a.rounds, a.batch, a.points)
    atomic_write_text(a.out, text)
    print(text)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
