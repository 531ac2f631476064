"""Inference latency against its floor: every method's predict_action, its encoder and one bare UNet forward, all
timed in the same interleaved rounds (omp_bench.bench.interleaved), at batch 1.

The floor of a policy call is its encoder plus NFE UNet forwards; `overhead` is the median over rounds of
call / floor, paired within a round. A one-step policy at the floor has overhead 1.0: anything above is Python and
tensor bookkeeping around the network (normalisation, noise, the sampler's time grid, slicing the chunk).

`onnx`: each method's sampler is also exported as an ONNX graph (model/onnx_export.py, the same weights) and
onnxruntime's call (noise drawn, graph run, on as many threads as torch) is timed in the same rounds: its rows have
runtime `onnxruntime`, their floor is torch's encoder + NFE forwards, and `vs torch` is the median per-round ratio
of its call to torch's.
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
    runtime: str = "torch"  # torch | onnxruntime
    vs_torch: float | None = None  # this call / torch's call, median of per-round ratios (onnxruntime rows)
    vs_torch_low: float | None = None
    vs_torch_high: float | None = None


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


def _onnx_call(policy, cfg, obs, threads: int):
    """onnxruntime's call on the ONNX graph of `policy`'s sampler: the noise drawn, the graph run."""
    from omp_bench.model import onnx_export

    example = {k: v.repeat(2, *[1] * (v.dim() - 1)) for k, v in obs.items()}  # traced at batch 2, run at 1
    sess = onnx_export.session(onnx_export.to_onnx(policy, cfg, example), threads)
    feed = {k: v.cpu().numpy() for k, v in obs.items()}
    rng = np.random.default_rng(0)
    shape = (1, policy.horizon, policy.action_dim)
    return lambda: onnx_export.run_session(sess, feed, rng.standard_normal(shape, dtype=np.float32))


def measure_floor_latency(methods: list[str], task: str, profile: str, device: str, rounds: int = 200,
                          warmup: int = 10, points: int | None = None, compile_: bool = False,
                          onnx: bool = False) -> list[FloorLatency]:
    threads = int(os.environ.get("OMP_BENCH_THREADS", "1"))
    torch.set_num_threads(threads)
    calls, policies = {}, {}
    for method in methods:
        cfg = resolve(method, task, 0, profile)
        policy = build(cfg, device).eval()
        obs = synthetic_batch(cfg, 1, points or cfg.env.points, device)["obs"]
        if onnx:  # exported before compiling: the exporter traces the eager modules
            calls[(method, "onnxruntime")] = _onnx_call(policy, cfg, obs, threads)
        if compile_:
            policy.compile_unet()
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
            enc, fwd = t[(method, "encoder")], t[(method, "forward")]
            floor = enc + policy.nfe * fwd
            for runtime, call in (("torch", t[(method, "call")]), ("onnxruntime", t.get((method, "onnxruntime")))):
                if call is None:
                    continue
                med, low, high = interleaved.median_interval(call)
                vs_torch = (None,) * 3 if runtime == "torch" else \
                    interleaved.paired_ratio(t, (method, "onnxruntime"), (method, "call"))
                rows.append(FloorLatency(method, clock, policy.nfe, sum(p.numel() for p in policy.parameters()) / 1e6,
                                         med * 1e3, low * 1e3, high * 1e3, float(np.median(enc)) * 1e3,
                                         float(np.median(fwd)) * 1e3, *interleaved.median_interval(call / floor),
                                         rounds, 1.0 / med, policy.n_action_steps / med, runtime, *vs_torch))
    return rows


COLUMNS = [("method", "method"), ("runtime", "runtime"), ("clock", "clock"), ("nfe", "NFE"),
           ("params_m", "params (M)"), ("call_ms", "call (ms)"), ("call_low_ms", "95% low"), ("call_high_ms", "95% high"),
           ("encoder_ms", "encoder (ms)"), ("unet_forward_ms", "one UNet forward (ms)"),
           ("overhead", "call / floor"), ("overhead_low", "low"), ("overhead_high", "high"), ("chunk_hz", "chunks/s"),
           ("vs_torch", "vs torch"), ("vs_torch_low", "low"), ("vs_torch_high", "high"), ("rounds", "rounds")]
