"""CUDA float32 precision (TF32): the `train.tf32` setting and the record of what was in effect.

Why it matters: torch runs cuDNN convolutions in TF32 by default on Ampere and later GPUs (the paper's RTX 4090),
and under TF32 the DDE target's error grows like 1/epsilon, so OMP-DDE's epsilon table depends on a flag nobody set.
The setting uses torch's `fp32_precision` API (mixing it with the legacy `allow_tf32` flags is an error in torch
2.13). On a CPU the flags change nothing: every float32 matmul and convolution is IEEE float32.
"""
from __future__ import annotations


def _backends():
    import torch

    return torch.backends.cuda.matmul, torch.backends.cudnn.conv


def apply_tf32(tf32: bool | None) -> None:
    """None: leave torch's defaults (matmul IEEE fp32, cuDNN conv TF32); True: TF32 for both; False: neither."""
    if tf32 is None:
        return
    matmul, conv = _backends()
    matmul.fp32_precision = conv.fp32_precision = "tf32" if tf32 else "ieee"


def effective(device: str) -> dict[str, str]:
    """The float32 precision that matmuls and cuDNN convolutions on `device` run at, and the raw torch flags."""
    matmul, conv = _backends()
    flags = {"cuda_matmul_fp32_precision": matmul.fp32_precision, "cudnn_conv_fp32_precision": conv.fp32_precision}
    if not str(device).startswith("cuda"):
        return {"matmul": "ieee", "conv": "ieee", **flags, "note": "TF32 is CUDA-only: CPU float32 is IEEE"}
    # "none" inherits the global default, which is IEEE float32 for matmul
    return {"matmul": "tf32" if matmul.fp32_precision == "tf32" else "ieee",
            "conv": "tf32" if conv.fp32_precision == "tf32" else "ieee", **flags}


def describe(record: dict | None) -> str:
    """One line for a table's caption from an environment.json `precision` record: the float32 precision, and bf16
    autocast when the run trained under it (train.amp; recorded since 2026-12-15, older records have no key)."""
    if not record:
        return "precision not recorded"
    fp32 = f"float32 matmul {record.get('matmul')}, conv {record.get('conv')}"
    if record.get("autocast"):
        return f"{record['autocast']} autocast of the forward passes (weights and optimiser {fp32})"
    return fp32
