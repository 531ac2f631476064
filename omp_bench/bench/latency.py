"""Inference latency against its floor: every method's predict_action, its encoder and one bare UNet forward, all
timed in the same interleaved rounds (omp_bench.bench.interleaved), at batch 1.

The floor of a policy call is its encoder plus NFE UNet forwards; `overhead` is the median over rounds of
call / floor, paired within a round. A one-step policy at the floor has overhead 1.0: anything above is Python and
tensor bookkeeping around the network (normalisation, noise, the sampler's time grid, slicing the chunk).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from omp_bench.bench import interleaved
from omp_bench.bench.profiling import build, sync, synthetic_batch
from omp_bench.core.config import resolve


@dataclass
class FloorLatency:
    method: str
    clock: str
    nfe: int
    params_m: float
    call_ms: float  # median predict_action
    call_low_ms: float
    call_high_ms: float
    encoder_ms: float
    unet_forward_ms: float
    overhead: float  # call / (encoder + nfe x forward), median of per-round ratios
    overhead_low: float
    overhead_high: float
    rounds: int
    chunk_hz: float  # action chunks per second (1 / median call)
    actions_hz: float  # executed actions per second (chunk_hz x n_action_steps)


def reported_clock(device) -> str:
    """The clock whose rows feed figures (`plot speed-success`): the last of `clocks_for`."""
    return interleaved.clocks_for(device)[-1]


def _calls(policy, obs, device) -> dict:
    cond = policy.encode(obs)
    noise = torch.randn(1, policy.horizon, policy.action_dim, device=device)
    t = torch.ones(1, device=device)
    r = t if policy.objective.uses_r else None
    return {"call": lambda: policy.predict_action(obs), "encoder": lambda: policy.encode(obs),
            "forward": lambda: policy.unet(noise, t, cond, r=r)}


def measure_floor_latency(methods: list[str], task: str, profile: str, device: str, rounds: int = 200,
                          warmup: int = 10, points: int | None = None,
                          compile_: bool = False) -> list[FloorLatency]:
    torch.set_num_threads(int(os.environ.get("OMP_BENCH_THREADS", "1")))
    calls, policies = {}, {}
    for method in methods:
        cfg = resolve(method, task, 0, profile)
        policy = build(cfg, device).eval()
        if compile_:
            policy.compile_unet()
        obs = synthetic_batch(cfg, 1, points or cfg.env.points, device)["obs"]
        policies[method] = policy
        with torch.no_grad():
            for part, fn in _calls(policy, obs, device).items():
                calls[(method, part)] = fn
    with torch.no_grad():
        times = interleaved.time_interleaved(calls, rounds, warmup, sync=lambda: sync(device))
    rows = []
    for clock in interleaved.clocks_for(device):
        t = times[clock]
        for method, policy in policies.items():
            call, enc, fwd = t[(method, "call")], t[(method, "encoder")], t[(method, "forward")]
            med, low, high = interleaved.median_interval(call)
            ratio = interleaved.median_interval(call / (enc + policy.nfe * fwd))
            rows.append(FloorLatency(method, clock, policy.nfe, sum(p.numel() for p in policy.parameters()) / 1e6,
                                     med * 1e3, low * 1e3, high * 1e3, float(np.median(enc)) * 1e3,
                                     float(np.median(fwd)) * 1e3, *ratio, rounds, 1.0 / med,
                                     policy.n_action_steps / med))
    return rows


COLUMNS = [("method", "method"), ("clock", "clock"), ("nfe", "NFE"), ("params_m", "params (M)"),
           ("call_ms", "call (ms)"), ("call_low_ms", "95% low"), ("call_high_ms", "95% high"),
           ("encoder_ms", "encoder (ms)"), ("unet_forward_ms", "one UNet forward (ms)"),
           ("overhead", "call / floor"), ("overhead_low", "low"), ("overhead_high", "high"), ("chunk_hz", "chunks/s"),
           ("rounds", "rounds")]
