"""How far a training step is from the CPU's limit: its FLOPs (torch.utils.flop_counter.FlopCounterMode, forward
and backward of every counted op: matmuls, convolutions, attention), its rate, this CPU's measured matmul rate on
the same thread count (a 2048 x 2048 fp32 matmul), both per second of CPU time, and, for a step far from that rate, the ops its time goes to
(torch.profiler, self CPU time, with each op's own FLOP rate where the counter counts it)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

MATMUL_SIZE = 2048
FAR_FROM_PEAK = 0.5  # a step below half the matmul rate gets its per-op profile


def matmul_gflops(n: int = MATMUL_SIZE, repeats: int = 5) -> float:
    """The median rate of an n x n fp32 matmul on torch's current thread count, in GFLOP (2 n^3 a product) per
    second of this process's CPU time: on a shared machine the waits for a core do not count (on an idle one, with
    one thread, CPU and wall time agree)."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(n, n, generator=g), torch.rand(n, n, generator=g)
    torch.mm(a, b)  # warm-up: the first call allocates and picks its kernel
    seconds = []
    for _ in range(repeats):
        t0 = time.process_time()
        torch.mm(a, b)
        seconds.append(time.process_time() - t0)
    return 2 * n ** 3 / float(np.median(seconds)) / 1e9


def count_flops(step: Callable[[], object]) -> tuple[int, dict[str, int]]:
    """(total FLOPs of one call of `step`, FLOPs by aten op name, e.g. 'aten::convolution')."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        step()
    by_op = {str(op).replace(".", "::", 1): int(n) for op, n in counter.get_flop_counts().get("Global", {}).items()}
    return int(counter.get_total_flops()), by_op


@dataclass
class OpTime:
    op: str
    calls: int
    self_ms: float  # self CPU time in one step
    share: float  # of the step's summed self CPU time
    gflops_per_s: float | None  # the op's FLOPs over its self time, where the counter counts the op


def top_ops(step: Callable[[], object], flops_by_op: dict[str, int], k: int = 8) -> list[OpTime]:
    """The k ops with the most self CPU time in one call of `step` (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total_us = sum(e.self_cpu_time_total for e in events)
    events.sort(key=lambda e: -e.self_cpu_time_total)
    out = []
    for e in events[:k]:
        flops = flops_by_op.get(e.key)
        out.append(OpTime(e.key, int(e.count), e.self_cpu_time_total / 1e3, e.self_cpu_time_total / total_us,
                          flops / (e.self_cpu_time_total * 1e3) if flops else None))
    return out
