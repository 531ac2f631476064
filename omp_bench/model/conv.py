"""Conv1d written as pad + unfold + matmul.


At the UNet's sequence lengths (4 to 16) on CPU, `convolution_backward` dominates a training step; the same
convolution as an unfold and one matmul was measured 3.5x faster on the DP3-sized network's step. The module keeps
nn.Conv1d's parameters and state-dict keys, so checkpoints are interchangeable between the two forms.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class UnfoldConv1d(nn.Conv1d):
    """Drop-in nn.Conv1d (stride 1, dilation 1, groups 1, zero padding) computed as one matmul over the unfolded
    input. The unfold is built from k shifted slices of the padded input: their backward is a cheap sum of slices,
    where Tensor.unfold's strided-view backward was slower than the convolution itself."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, C_in, L)
        k = self.kernel_size[0]
        out_ch = self.weight.shape[0]
        if k == 1:
            y = torch.matmul(self.weight[:, :, 0], x)
        else:
            pad = self.padding[0]
            xp = F.pad(x, (pad, pad))
            length = xp.shape[2] - k + 1
            # (B, C_in, k, L_out) -> (B, C_in * k, L_out): the order of the weight's own (C_in, k) layout, so the
            # weight enters the matmul as a free view (a permuted copy of a 255 M-parameter net's weights per call
            # cost more than the convolutions)
            cols = torch.stack([xp[:, :, i:i + length] for i in range(k)], dim=2).flatten(1, 2)
            y = torch.matmul(self.weight.reshape(out_ch, -1), cols)
        if self.bias is not None:
            y = y + self.bias[None, :, None]
        return y


def conv1d(impl: str, in_ch: int, out_ch: int, kernel: int, padding: int = 0) -> nn.Conv1d:
    """The convolution the UNet uses for its stride-1 layers, by implementation name ('torch' or 'unfold')."""
    if impl == "unfold":
        return UnfoldConv1d(in_ch, out_ch, kernel, padding=padding)
    if impl == "torch":
        return nn.Conv1d(in_ch, out_ch, kernel, padding=padding)
    raise ValueError(f"unknown conv_impl {impl!r}; allowed: torch, unfold, auto")


def resolve_conv_impl(impl: str, device: str | torch.device) -> str:
    """'auto' picks the form measured faster on the device: unfold on CPU, cuDNN's nn.Conv1d on CUDA."""
    if impl != "auto":
        return impl
    return "torch" if torch.device(device).type == "cuda" else "unfold"
