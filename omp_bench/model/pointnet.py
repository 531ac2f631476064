"""DP3's observation encoder: a light PointNet over xyz plus a state MLP, per observation step."""
from __future__ import annotations

import torch
from torch import nn


def resolve_pointnet_backward(choice: str, device: str | torch.device) -> str:
    """How the PointNet's weight gradients are computed (network.pointnet_backward; the same values either way).
    'auto': pooled-points on the CPU, where it was measured faster; all-points elsewhere, where the backward of
    every point is cheap and `torch.unique`'s data-dependent size would make the host wait for the device."""
    if choice != "auto":
        return choice
    return "pooled-points" if torch.device(device).type == "cpu" else "all-points"


class PointNet(nn.Module):
    """Per-point MLP with LayerNorm, max-pooled over points, then a linear projection (DP3's encoder)."""

    def __init__(self, in_channels: int = 3, dims=(64, 128, 256), out_dim: int = 64,
                 backward: str = "auto"):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for d in dims:
            layers += [nn.Linear(prev, d), nn.LayerNorm(d), nn.ReLU()]
            prev = d
        self.mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(prev, out_dim), nn.LayerNorm(out_dim))
        self.backward_form = backward

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # (B, P, C) -> (B, out_dim)
        # The last ReLU after the pool: max over points commutes with the (monotone) ReLU, bit for bit, and the
        # gradient is the same (zero where a channel's maximum is negative), on P times fewer values.
        return self.project(torch.relu(self._pool(points)))

    def _pool(self, points: torch.Tensor) -> torch.Tensor:
        """Each channel's maximum over points of the last layer's pre-activation, (B, C).

        torch.max over points, as DP3 pools (pointnet_extractor.py: torch.max(x, 1)[0]): its backward sends each
        channel's gradient to the one point that holds the maximum (amax would split it among tied points, the zero
        pad's repeats). So only the points some channel picked get any gradient, about 27 of 256 per cloud on
        metaworld-drawer-close. `pooled-points` computes the weight gradients from those points alone: the whole
        cloud without a graph, then the picked points again with one, whose outputs carry the gradient while the
        value stays the whole pass's. The same gradients to float rounding, without the backward of every point
        (docs/results.md)."""
        body = self.mlp[:-1]
        form = resolve_pointnet_backward(getattr(self, "backward_form", "all-points"), points.device)
        if form == "all-points" or not torch.is_grad_enabled():
            return body(points).max(dim=1).values
        with torch.no_grad():
            pooled, picked = body(points).max(dim=1)  # (B, C) values and the point index of each
        b, p, _ = points.shape
        channels = pooled.shape[1]
        flat = (picked + p * torch.arange(b, device=points.device)[:, None]).flatten()  # (B * C) rows of (B * P)
        rows, row_of = torch.unique(flat, return_inverse=True)  # each picked point once
        again = body(points.flatten(0, 1)[rows])  # (R, C), with the graph
        chosen = again[row_of, torch.arange(channels, device=points.device).repeat(b)].view(b, channels)
        return pooled + (chosen - chosen.detach())  # the whole pass's value, the picked points' gradient


class DP3Encoder(nn.Module):
    """Encodes one observation step {point_cloud (B,P,3|6), agent_pos (B,D)} into a feature vector."""

    def __init__(self, state_dim: int, pointnet_dims=(64, 128, 256), pc_dim: int = 64, state_dims=(64, 64),
                 use_color: bool = False, pointnet_backward: str = "auto"):
        super().__init__()
        self.use_color = use_color
        self.pointnet = PointNet(6 if use_color else 3, pointnet_dims, pc_dim, pointnet_backward)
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
