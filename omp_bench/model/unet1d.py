"""ConditionalUnet1D (Diffusion Policy / DP3) with FiLM conditioning, an optional second time input (r, for
MeanFlow's average velocity) and taps on the down-stage features (for the dispersive loss)."""
from __future__ import annotations

import math

import torch
from torch import nn

from omp_bench.model.conv import conv1d, downsample, upsample


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        dtype = torch.promote_types(x.dtype, torch.float32)  # DP3's integer steps as float32; a float64 net keeps 64
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=dtype) * -(math.log(10000) / (half - 1)))
        arg = x.to(dtype)[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def time_mlp(dim: int) -> nn.Sequential:
    return nn.Sequential(SinusoidalPosEmb(dim), nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, n_groups: int, impl: str):
        super().__init__()
        self.block = nn.Sequential(conv1d(impl, in_ch, out_ch, kernel, padding=kernel // 2),
                                   nn.GroupNorm(n_groups, out_ch), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (per-channel scale and bias from the condition) between them; residual 1x1 conv."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel: int, n_groups: int, impl: str):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(in_ch, out_ch, kernel, n_groups, impl),
                                     Conv1dBlock(out_ch, out_ch, kernel, n_groups, impl)])
        self.out_ch = out_ch
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_ch * 2))
        self.residual = conv1d(impl, in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x, cond):
        out = self.blocks[0](x)
        scale, bias = self.cond_encoder(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.blocks[1](scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """x: (B, T, A) action chunk; t (and optionally r): (B,) times; global_cond: (B, G) observation features.

    forward(..., return_features=True) also returns the skip features of every down stage but the last
    (MP1's `down_latents[:-1]`), the layers MP1's dispersive loss reads.
    """

    def __init__(self, input_dim: int, global_cond_dim: int, down_dims=(512, 1024, 2048), kernel_size: int = 5,
                 n_groups: int = 8, step_embed_dim: int = 128, blocks_per_stage: int = 2, mid_blocks: int = 2,
                 use_r_embedding: bool = False, conv_impl: str = "torch"):
        super().__init__()
        self.time_embed = time_mlp(step_embed_dim)
        self.r_embed = time_mlp(step_embed_dim) if use_r_embedding else None
        cond_dim = step_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:]))

        def res(i, o):
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups, conv_impl)

        self.down = nn.ModuleList()
        for ind, (d_in, d_out) in enumerate(in_out):
            last = ind == len(in_out) - 1
            blocks = [res(d_in, d_out)] + [res(d_out, d_out) for _ in range(blocks_per_stage - 1)]
            down = downsample(conv_impl, d_out) if not last else nn.Identity()
            self.down.append(nn.ModuleList([nn.ModuleList(blocks), down]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([res(mid, mid) for _ in range(mid_blocks)])
        self.up = nn.ModuleList()
        for d_in, d_out in reversed(in_out[1:]):
            blocks = [res(d_out * 2, d_in)] + [res(d_in, d_in) for _ in range(blocks_per_stage - 1)]
            self.up.append(nn.ModuleList([nn.ModuleList(blocks), upsample(conv_impl, d_in)]))
        start = down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, kernel_size, n_groups, conv_impl),
                                   conv1d(conv_impl, start, input_dim, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, global_cond: torch.Tensor, r: torch.Tensor | None = None,
                return_features: bool = False):
        x = x.transpose(1, 2)  # (B, A, T)
        emb = self.time_embed(t.reshape(-1).expand(x.shape[0]) if t.numel() == 1 else t.reshape(-1))
        if self.r_embed is not None:
            if r is None:
                raise ValueError("this UNet embeds r as well as t; pass r")
            emb = emb + self.r_embed(r.reshape(-1).expand(x.shape[0]) if r.numel() == 1 else r.reshape(-1))
        cond = torch.cat([emb, global_cond], dim=-1)
        skips = []
        for blocks, down in self.down:
            for block in blocks:
                x = block(x, cond)
            skips.append(x)
            x = down(x)
        features = skips[:-1]  # MP1's dispersive layers: every down stage but the last
        for block in self.mid:
            x = block(x, cond)
        for blocks, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            for block in blocks:
                x = block(x, cond)
            x = up(x)
        out = self.final(x).transpose(1, 2)
        return (out, features) if return_features else out
