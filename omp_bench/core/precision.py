"""CUDA float32 precision (TF32): the `train.tf32` setting and the record of what was in effect.

Why it matters: torch runs cuDNN convolutions in TF32 by default on Ampere and later GPUs (the paper's RTX 4090),
and under TF32 the DDE target's error grows like 1/epsilon, so OMP-DDE's epsilon table depends on a flag nobody set.
The setting uses torch's `fp32_precision` API (mixing it with the legacy `allow_tf32` flags is an error in torch
2.13). On a CPU the flags change nothing: every float32 matmul and convolution is IEEE float32.

`ieee_float32` is the other way round: a region (OMP-DDE's difference passes, `objective.dde_precision: fp32`) at
IEEE float32 whatever the flags and `train.amp` chose for the rest of the step.
"""
from __future__ import annotations

import contextlib


def _backends():
    import torch

    return torch.backends.cuda.matmul, torch.backends.cudnn.conv


def apply_tf32(tf32: bool | None) -> None:
    """None: leave torch's defaults (matmul IEEE fp32, cuDNN conv TF32); True: TF32 for both; False: neither."""
    if tf32 is None:
        return
    matmul, conv = _backends()
    matmul.fp32_precision = conv.fp32_precision = "tf32" if tf32 else "ieee"


@contextlib.contextmanager
def ieee_float32(device_type: str, enabled: bool = True):
    """IEEE float32 inside: autocast off on `device_type`, matmul and cuDNN conv at `ieee`; the flags the step had
    are restored after. Inputs are the caller's to cast (a bf16 tensor stays bf16): see `at_least_float32`.
    enabled False: nothing changes (the region runs at the step's precision)."""
    import torch

    if not enabled:
        yield
        return
    matmul, conv = _backends()
    saved = matmul.fp32_precision, conv.fp32_precision
    no_autocast = (torch.autocast(device_type, enabled=False) if torch.amp.is_autocast_available(device_type)
                   else contextlib.nullcontext())  # e.g. the meta device, a CUDA stand-in, has no autocast
    matmul.fp32_precision = conv.fp32_precision = "ieee"
    try:
        with no_autocast:
            yield
    finally:
        matmul.fp32_precision, conv.fp32_precision = saved


def at_least_float32(*tensors):
    """bf16 or float16 tensors (e.g. a condition computed under autocast) as float32; float32 and float64 as given."""
    import torch

    return tuple(x.to(torch.promote_types(x.dtype, torch.float32)) for x in tensors)


def effective(device: str, conv_impl: str | None = None) -> dict[str, str]:
    """The float32 precision that matmuls and the UNet's convolutions on `device` run at, and the raw torch flags.
    `conv_impl` is the network's resolved form (model.conv.resolve_conv_impl): the unfold form computes its
    convolutions as matmuls, so they run at the matmul precision, whatever cuDNN's flag says."""
    matmul, conv = _backends()
    flags = {"cuda_matmul_fp32_precision": matmul.fp32_precision, "cudnn_conv_fp32_precision": conv.fp32_precision}
    if conv_impl is not None:
        flags["conv_impl"] = conv_impl
    if not str(device).startswith("cuda"):
        return {"matmul": "ieee", "conv": "ieee", **flags, "note": "TF32 is CUDA-only: CPU float32 is IEEE"}
    # "none" inherits the global default, which is IEEE float32 for matmul
    matmul_precision = "tf32" if matmul.fp32_precision == "tf32" else "ieee"
    conv_precision = "tf32" if conv.fp32_precision == "tf32" else "ieee"
    return {"matmul": matmul_precision, "conv": matmul_precision if conv_impl == "unfold" else conv_precision, **flags}


# what a caption says of OMP-DDE's difference passes, by objective.dde_precision
DDE_PASSES = {"fp32": "OMP-DDE's du/dt passes IEEE float32 (objective.dde_precision fp32)",
              "inherit": "OMP-DDE's du/dt passes at the step's precision (objective.dde_precision inherit)"}


def describe(record: dict | None) -> str:
    """One line for a table's caption from an environment.json `precision` record: the float32 precision, bf16
    autocast when the run trained under it (train.amp; recorded since 2026-12-15, older records have no key), and
    the precision of OMP-DDE's difference passes (a DDE run's objective.dde_precision, recorded since 2026-12-16;
    before, they ran at the step's precision, which the rest of the line states)."""
    if not record:
        return "precision not recorded"
    fp32 = f"float32 matmul {record.get('matmul')}, conv {record.get('conv')}"
    if record.get("autocast"):
        fp32 = f"{record['autocast']} autocast of the forward passes (weights and optimiser {fp32})"
    dde = DDE_PASSES.get(record.get("dde_precision"))
    return f"{fp32}; {dde}" if dde else fp32
