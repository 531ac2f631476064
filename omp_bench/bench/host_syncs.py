"""Counting what makes the host wait for the training device in one training step (`omp-bench bench syncs`).

A dispatch mode sees every aten call and counts those that block the host on an accelerator: a read of a device
value (`_local_scalar_dense`: `.item()`, `bool()`, `float()`; `equal`; `nonzero`, whose output size is data; a
copy to the host) and a copy from the host that is not `non_blocking` (from pageable memory it waits for the
queue). On the `meta` device, a stand-in for CUDA (shapes without data: a step computes nothing, so even the paper
network costs seconds), each read is answered with a placeholder (1 for a number, every index for `nonzero`) and
the step runs on as it would; on CUDA the real value is read. On the CPU nothing waits and nothing is counted.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from omp_bench.core.config import resolve
from omp_bench.data.replay import SequenceDataset
from omp_bench.data.zarr_io import write_dataset
from omp_bench.envs import tasks
from omp_bench.model.policy import build_policy
from omp_bench.run.step import optimisation, train_step

aten = torch.ops.aten


def _on_device(t) -> bool:
    return isinstance(t, torch.Tensor) and t.device.type != "cpu"


class HostSyncs(TorchDispatchMode):
    """`with HostSyncs() as syncs: ...`, then `syncs.events`: one name per wait, in order ('item', 'equal',
    'nonzero', 'to host', 'blocking copy to device')."""

    def __init__(self):
        super().__init__()
        self.events: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        read = self._read(func, args, kwargs)
        if read is not None:
            what, source, placeholder = read
            self.events.append(what)
            if source.device.type == "meta":  # no data to read: answer as a device would, and go on
                return placeholder()
        elif self._blocking_copy_to_device(func, args, kwargs):
            self.events.append("blocking copy to device")
        return func(*args, **kwargs)

    @staticmethod
    def _read(func, args, kwargs):
        """(name, the device tensor read, the placeholder answer on meta) when `func` reads a device value."""
        first = args[0] if args else None
        if func is aten._local_scalar_dense.default and _on_device(first):
            return "item", first, lambda: True if first.dtype == torch.bool else 1
        if func is aten.equal.default and (_on_device(first) or _on_device(args[1])):
            return "equal", first if _on_device(first) else args[1], lambda: True
        if func is aten.nonzero.default and _on_device(first):
            return "nonzero", first, lambda: torch.empty((first.numel(), first.dim()), dtype=torch.long,
                                                         device=first.device)
        if (func is aten._to_copy.default and _on_device(first) and kwargs.get("device") is not None
                and torch.device(kwargs["device"]).type == "cpu"):
            return "to host", first, lambda: torch.ones(first.shape, dtype=kwargs.get("dtype") or first.dtype)
        if func is aten.copy_.default and not _on_device(first) and _on_device(args[1]):
            return "to host", args[1], lambda: first.fill_(1)
        return None

    @staticmethod
    def _blocking_copy_to_device(func, args, kwargs) -> bool:
        first = args[0] if args else None
        if func is aten._to_copy.default and isinstance(first, torch.Tensor) and not _on_device(first):
            device = kwargs.get("device")
            return device is not None and torch.device(device).type != "cpu" and not kwargs.get("non_blocking")
        if func is aten.copy_.default and _on_device(first) and isinstance(args[1], torch.Tensor):
            return not _on_device(args[1]) and not (args[2] if len(args) > 2 else kwargs.get("non_blocking"))
        return False


@dataclass
class StepSyncs:
    method: str
    device: str
    per_step: int  # the waits of one steady-state step: a batch from the sampler, then train_step
    events: str  # what they were, in order


def step_syncs(method: str, device: str = "meta", profile: str = "smoke", task: str = "metaworld-reach",
               batch: int = 8, points: int = 64) -> StepSyncs:
    """The host waits of a steady-state training step of `method` on `device`: the sampler's batch from the
    buffer on the device, then the run's own train_step (training's optimiser, schedule, EMA and clip), counted
    on the third step (the first two allocate the optimiser state and move the schedules' constants)."""
    # the fused AdamW kernel has no meta implementation; foreach is the same update (tests/run/test_step.py)
    impl = {"train": {"optimizer_impl": "foreach"}} if torch.device(device).type == "meta" else {}
    cfg = resolve(method, task, 0, profile, impl)
    action_dim, state_dim = tasks.dims(task)
    with tempfile.TemporaryDirectory() as folder:
        ds = synthetic_dataset(Path(folder) / "d.zarr", cfg, action_dim, state_dim, points)
    torch.manual_seed(0)
    policy = build_policy(cfg, action_dim, state_dim, device)
    policy.fit_normalizers(ds.action, ds.state, ds.point_cloud)
    ds.to_device(device)
    optimizer, scheduler, ema = optimisation(cfg, policy, total_steps=100)
    batches = ds.epoch(batch, torch.Generator().manual_seed(0), steps=3, drop_last=False)
    for i in range(3):
        with HostSyncs() as syncs:
            train_step(policy, next(batches), optimizer, scheduler, ema, cfg.train.grad_clip, i, amp=cfg.train.amp)
    return StepSyncs(method, str(device), len(syncs.events), ", ".join(syncs.events) or "-")


def synthetic_dataset(path: Path, cfg, action_dim: int, state_dim: int, points: int) -> SequenceDataset:
    """Two short random episodes shaped like the task's demonstrations, written and read back as a run's are."""
    rng = np.random.default_rng(0)
    rows = 40
    write_dataset(path, {"point_cloud": rng.random((rows, points, 6), dtype=np.float32),
                         "state": rng.random((rows, state_dim), dtype=np.float32),
                         "action": rng.random((rows, action_dim), dtype=np.float32) * 2 - 1}, np.array([20, 40]))
    h = cfg.horizon
    return SequenceDataset(path, h.horizon, h.n_obs_steps, h.n_action_steps)
