"""Training memory and inference latency, measured honestly on any device.

Memory: one training step per configuration, each in a fresh subprocess (so one configuration's allocator state
cannot leak into the next). On CUDA: peak allocated and reserved memory (reset before, synchronised after). On
CPU: peak resident memory above the process's level just before the step, and, on every device, the bytes autograd
saves for backward (counted once per storage with saved-tensor hooks), which does not depend on the device.

Latency: omp_bench.bench.latency (every method's call, encoder and bare UNet forward in interleaved rounds).
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from omp_bench.core import allocator
from omp_bench.core import stack as envinfo
from omp_bench.envs import tasks
from omp_bench.core.config import resolve
from omp_bench.run.step import optimisation, train_step


def synthetic_batch(cfg, batch: int, points: int, device) -> dict:
    """A batch shaped like the task's data (random values: memory and time do not depend on them)."""
    action_dim, state_dim = tasks.dims(cfg.task)
    h = cfg.horizon
    g = torch.Generator().manual_seed(0)
    return {"obs": {"point_cloud": torch.rand(batch, h.n_obs_steps, points, 3, generator=g).to(device),
                    "agent_pos": torch.rand(batch, h.n_obs_steps, state_dim, generator=g).to(device)},
            "action": torch.rand(batch, h.horizon, action_dim, generator=g).to(device) * 2 - 1}


def build(cfg, device):
    from omp_bench.model.policy import build_policy

    action_dim, state_dim = tasks.dims(cfg.task)
    policy = build_policy(cfg, action_dim, state_dim, device)
    # normalisers fitted on a batch so that inputs are in range, as after fitting on a dataset
    b = synthetic_batch(cfg, 8, 64, "cpu")
    policy.fit_normalizers(b["action"], b["obs"]["agent_pos"], b["obs"]["point_cloud"])
    return policy.to(device)


@dataclass
class TrainingStep:
    """A call that runs one training step on `batch` exactly as training does (run/step.py `train_step`, with
    training's AdamW, cosine schedule, EMA, gradient clip and bf16 autocast (train.amp) from cfg.train); keeps
    that state for held_mb."""

    cfg: object
    policy: torch.nn.Module
    batch: dict
    optimizer: torch.optim.Optimizer
    scheduler: object
    ema: object

    def __call__(self) -> dict:
        return train_step(self.policy, self.batch, self.optimizer, self.scheduler, self.ema, self.cfg.train.grad_clip,
                          amp=self.cfg.train.amp)

    def held_mb(self) -> float:
        """The tensors training holds between steps, each storage once: weights, buffers and gradients, AdamW's
        state, the EMA's (the same for every method; the paper's GPU table includes them, the peaks here do not)."""
        tensors = [*self.policy.parameters(), *self.policy.buffers(),
                   *(p.grad for p in self.policy.parameters() if p.grad is not None),
                   *(v for state in self.optimizer.state.values() for v in state.values()
                     if isinstance(v, torch.Tensor)),
                   *self.ema.model.parameters(), *self.ema.model.buffers(), *self.ema.state_dict()["shadow_params"]]
        storages = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}
        return sum(storages.values()) / 2**20


def training_step(cfg, policy, batch: dict) -> TrainingStep:
    allocator.retain_freed_memory()  # as a training process allocates (core/allocator.py)
    optimizer, scheduler, ema = optimisation(cfg, policy, total_steps=10**6)  # its length changes no work
    return TrainingStep(cfg, policy, batch, optimizer, scheduler, ema)


def sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


class SavedTensorCounter:
    """Counts the bytes autograd saves for backward, each storage once."""

    def __init__(self):
        self.bytes = 0
        self._seen: set[int] = set()

    def pack(self, t: torch.Tensor):
        try:
            key = t.untyped_storage().data_ptr()
            size = t.untyped_storage().nbytes()
        except (RuntimeError, NotImplementedError):  # e.g. tensors without storage (functorch wrappers)
            key, size = id(t), t.numel() * t.element_size()
        if key not in self._seen:
            self._seen.add(key)
            self.bytes += size
        return t

    @staticmethod
    def unpack(t):
        return t

    def hooks(self):
        return torch.autograd.graph.saved_tensors_hooks(self.pack, self.unpack)


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def rss_peak_bytes() -> int:
    """The process's peak resident set size since the last reset_rss_peak (Linux VmHWM)."""
    return _status_kib("VmHWM") * 1024


def current_rss_bytes() -> int:
    return _status_kib("VmRSS") * 1024


def reset_rss_peak() -> None:
    """Return freed heap pages to the OS, then restart the peak (VmHWM) at the current RSS (Linux clear_refs 5),
    so the next peak measures one window, not the process's history."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the peak may include pooled memory
        pass
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


@dataclass
class MemoryResult:
    method: str
    task: str
    horizon: int
    points: int
    batch: int
    device: str
    params_m: float
    step_seconds: float
    saved_for_backward_mb: float
    held_mb: float | None = None  # weights, gradients, AdamW and EMA state between steps (TrainingStep.held_mb)
    peak_allocated_mb: float | None = None  # CUDA
    peak_reserved_mb: float | None = None  # CUDA
    peak_rss_above_baseline_mb: float | None = None  # CPU
    amp: bool = False  # train.amp: the step's forward passes under bf16 autocast


def measure_step_memory(method: str, task: str, horizon: int, points: int, batch: int, profile: str,
                        device: str, overrides: dict | None = None) -> MemoryResult:
    """One training step (run/step.py's, as training runs it) of one configuration, in this process."""
    torch.set_num_threads(int(os.environ.get("OMP_BENCH_THREADS", "1")))
    n_act = min(3, horizon - 1) if horizon <= 4 else horizon // 2
    cfg = resolve(method, task, 0, profile, {"horizon": {"horizon": horizon, "n_action_steps": n_act},
                                             **(overrides or {})})
    policy = build(cfg, device)
    step = training_step(cfg, policy, synthetic_batch(cfg, batch, points, device))
    is_cuda = torch.device(device).type == "cuda"
    counter = SavedTensorCounter()

    # A warm-up step first allocates AdamW's state (2x the weights), which would otherwise be most of the CPU
    # figure; the measured step then shows what the step itself needs (activations, saved tensors, derivative
    # temporaries, the gradients it allocates again after zero_grad(set_to_none=True), the clip's and the EMA's
    # temporaries). On CUDA the peak still includes weights, EMA copy, gradients and optimiser state, as the
    # paper's table does.
    step()
    if is_cuda:
        sync(device)
        torch.cuda.reset_peak_memory_stats(device)
    reset_rss_peak()
    baseline_rss = current_rss_bytes()
    t0 = time.perf_counter()
    with counter.hooks():  # only the forward saves tensors; the optimiser, clip and EMA run without autograd
        step()
    sync(device)
    seconds = time.perf_counter() - t0
    res = MemoryResult(method, task, horizon, points, batch, str(device),
                       sum(p.numel() for p in policy.parameters()) / 1e6, seconds, counter.bytes / 2**20,
                       step.held_mb(), amp=cfg.train.amp)
    if is_cuda:
        res.peak_allocated_mb = torch.cuda.max_memory_allocated(device) / 2**20
        res.peak_reserved_mb = torch.cuda.max_memory_reserved(device) / 2**20
    else:
        res.peak_rss_above_baseline_mb = max(0, rss_peak_bytes() - baseline_rss) / 2**20
    return res


def memory_in_subprocess(method, task, horizon, points, batch, profile, device, overrides=None) -> MemoryResult:
    """Run measure_step_memory in a fresh interpreter and return its result."""
    args = json.dumps({"method": method, "task": task, "horizon": horizon, "points": points, "batch": batch,
                       "profile": profile, "device": device, "overrides": overrides or {}})
    code = ("import json,sys; from dataclasses import asdict; from omp_bench.bench.profiling import measure_step_memory;"
            "a=json.loads(sys.argv[1]); print('RESULT', json.dumps(asdict(measure_step_memory(**a))))")
    out = subprocess.run([sys.executable, "-c", code, args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"memory probe failed for {method} h{horizon} p{points}: {out.stderr.strip()[-500:]}")
    line = next(l for l in out.stdout.splitlines() if l.startswith("RESULT "))
    return MemoryResult(**json.loads(line[len("RESULT "):]))


# -- latency ----------------------------------------------------------------------------------------------------
def time_calls(fn, device, calls: int, warmup: int) -> np.ndarray:
    """Seconds per call, synchronising the device before and after every timed call."""
    for _ in range(warmup):
        fn()
    out = np.empty(calls)
    for i in range(calls):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        out[i] = time.perf_counter() - t0
    return out


def header(device: str, dtype: str = "float32", batch: int | None = None, compiled: bool | None = None) -> dict:
    h = {"device": envinfo.device_name(device), "dtype": dtype, "torch": torch.__version__,
         "threads": int(os.environ.get("OMP_BENCH_THREADS", "1"))}
    if batch is not None:
        h["batch"] = batch
    if compiled is not None:
        h["torch.compile"] = compiled
    return h


def save_json(path: Path, header_: dict, rows: list) -> None:
    from omp_bench.core.store import atomic_write_json

    atomic_write_json(path, {"header": header_, "rows": [asdict(r) for r in rows]})


def markdown(header_: dict, rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """A Markdown table with a one-line header saying how the numbers were obtained."""
    head = ", ".join(f"{k}: {v}" for k, v in header_.items())
    lines = [f"_{head}_", "", "| " + " | ".join(t for _, t in columns) + " |",
             "|" + "---|" * len(columns)]
    for r in rows:
        cells = []
        for key, _ in columns:
            v = r.get(key)
            cells.append("-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- training-step speed: the convolution's two forms, and the encoder's share -----------------------------------
@dataclass
class StepTimeResult:
    network: str
    conv_impl: str
    params_m: float
    batch: int
    step_seconds: float  # median over timed steps
    encoder_share: float  # fraction of a step's forward + backward spent in the point-cloud encoder
    gflop: float = 0.0  # one step's FLOPs, forward and backward (bench/step_rate.py)
    gflops_per_s: float = 0.0  # per second of CPU time (all threads), as step_rate.matmul_gflops
    top_ops: list | None = None  # where the step's time goes (step_rate.top_ops), for a step far from the peak


def measure_train_step(method: str, task: str, profile: str, conv_impl: str, batch: int, points: int,
                       steps: int = 3, device: str = "cpu", peak_gflops: float | None = None) -> StepTimeResult:
    """The step's time, its encoder's share and FLOP rate; below half of `peak_gflops` (the CPU's matmul rate),
    also the ops its time goes to."""
    from omp_bench.bench import step_rate

    torch.set_num_threads(int(os.environ.get("OMP_BENCH_THREADS", "1")))
    cfg = resolve(method, task, 0, profile, {"network": {"conv_impl": conv_impl}})
    policy = build(cfg, device)
    b = synthetic_batch(cfg, batch, points, device)
    step = training_step(cfg, policy, b)
    step()  # warm-up
    c0 = time.process_time()
    times = time_calls(step, device, steps, warmup=0)
    cpu_seconds = (time.process_time() - c0) / steps  # the rate's clock: a shared machine's waits do not count

    def encoder_fwd_bwd():  # a timing probe of the encoder's share, not a training step: nothing is updated
        policy.encode(b["obs"]).sum().backward()

    enc = time_calls(encoder_fwd_bwd, device, steps, warmup=1)
    med = float(np.median(times))
    flops, by_op = step_rate.count_flops(step)
    result = StepTimeResult(f"{profile} {tuple(cfg.network.down_dims)}", conv_impl,
                            sum(p.numel() for p in policy.parameters()) / 1e6, batch, med,
                            float(np.median(enc)) / med, flops / 1e9, flops / cpu_seconds / 1e9)
    if peak_gflops is not None and result.gflops_per_s < step_rate.FAR_FROM_PEAK * peak_gflops:
        result.top_ops = step_rate.top_ops(step, by_op)
    return result
