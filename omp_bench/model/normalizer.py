"""Limits-mode normaliser: per-dimension min-max to [-1, 1], fitted on the training data (DP3's 'limits')."""
from __future__ import annotations

import torch
from torch import nn


class LimitsNormalizer(nn.Module):
    """Maps each feature dimension (the last axis) to [-1, 1]; a constant dimension maps to 0.

    Its statistics are buffers, so they travel with the policy's state dict and checkpoints.
    """

    def __init__(self, dim: int, range_eps: float = 1e-4):
        super().__init__()
        self.range_eps = range_eps
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> "LimitsNormalizer":
        flat = data.reshape(-1, data.shape[-1]).float()
        lo, hi = flat.min(0).values, flat.max(0).values
        span = hi - lo
        constant = span < self.range_eps
        span = torch.where(constant, torch.full_like(span, 2.0), span)
        scale = 2.0 / span
        offset = -1.0 - scale * lo
        offset = torch.where(constant, -lo, offset)  # constant dimension -> 0, the midpoint
        self.scale.copy_(scale)
        self.offset.copy_(offset)
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset) / self.scale
