"""DP3's observation encoder: a light PointNet over xyz plus a state MLP, per observation step."""
from __future__ import annotations

import torch
from torch import nn


class PointNet(nn.Module):
    """Per-point MLP with LayerNorm, max-pooled over points, then a linear projection (DP3's encoder)."""

    def __init__(self, in_channels: int = 3, dims=(64, 128, 256), out_dim: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for d in dims:
            layers += [nn.Linear(prev, d), nn.LayerNorm(d), nn.ReLU()]
            prev = d
        self.mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # (B, P, C) -> (B, out_dim)
        # torch.max over points, as DP3 pools (pointnet_extractor.py: torch.max(x, 1)[0]): its backward sends each
        # channel's gradient to the one point that holds the maximum. amax splits it among tied points (the zero
        # pad's repeats) with a mask, a count and a division over the whole (B, P, C) feature: 6-10% of the quick
        # training step on the CPU (docs/results.md). The weight gradients are equal but for rounding.
        return self.project(self.mlp(points).max(dim=1).values)


class DP3Encoder(nn.Module):
    """Encodes one observation step {point_cloud (B,P,3|6), agent_pos (B,D)} into a feature vector."""

    def __init__(self, state_dim: int, pointnet_dims=(64, 128, 256), pc_dim: int = 64, state_dims=(64, 64),
                 use_color: bool = False):
        super().__init__()
        self.use_color = use_color
        self.pointnet = PointNet(6 if use_color else 3, pointnet_dims, pc_dim)
        layers: list[nn.Module] = []
        prev = state_dim
        for i, d in enumerate(state_dims):
            layers.append(nn.Linear(prev, d))
            if i < len(state_dims) - 1:
                layers.append(nn.ReLU())
            prev = d
        self.state_mlp = nn.Sequential(*layers)
        self.out_dim = pc_dim + prev

    def forward(self, point_cloud: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        pts = point_cloud if self.use_color else point_cloud[..., :3]
        return torch.cat([self.pointnet(pts), self.state_mlp(agent_pos)], dim=-1)
