"""Moving values between the host and the training device without stalling the host more than once a step.

On CUDA, kernels are queued and the host runs ahead; anything that reads a device value (`.item()`, `bool()`,
`float()`, `nonzero`) or copies pageable host memory to the device waits for the queue to drain. A training step
reads the device once (`read_scalars`: its loss terms and gradient norm in one transfer) and copies host values to
the device without blocking (`to_device`). omp_bench.bench.host_syncs counts both.
"""
from __future__ import annotations

import functools

import torch


def to_device(t: torch.Tensor, device) -> torch.Tensor:
    """A host tensor on `device` without blocking the host: on CUDA from page-locked memory, asynchronously (the
    caching host allocator keeps the pinned copy until the transfer is done); itself on the CPU."""
    device = torch.device(device)
    if device.type == "cpu":
        return t
    if device.type == "cuda":
        t = t.pin_memory()
    return t.to(device, non_blocking=True)


def read_scalars(values: list) -> list[float]:
    """The values (0-dim tensors or numbers) as Python floats, the tensors read from the device in ONE transfer.
    Read at a common dtype that holds each exactly (float32 for bf16/float32 terms), so each float is what
    `.item()` of its own tensor gives."""
    tensors = [v for v in values if isinstance(v, torch.Tensor)]
    if not tensors:
        return [float(v) for v in values]
    dtype = functools.reduce(torch.promote_types, (t.dtype for t in tensors), torch.float32)
    device = tensors[0].device
    read = iter(torch.stack([t.detach().reshape(()).to(device, dtype) for t in tensors]).tolist())
    return [next(read) if isinstance(v, torch.Tensor) else float(v) for v in values]
