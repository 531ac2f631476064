"""The PointNet encoder pools as DP3's does (torch.max over points)."""
import torch

from omp_bench.model.pointnet import PointNet


def test_each_channels_gradient_reaches_one_point_even_where_points_tie():
    """DP3's torch.max(x, 1)[0] sends a channel's gradient to one point; amax would split it among the zero pad's
    repeated points (then several points per channel get a share)."""
    torch.manual_seed(0)
    encoder = PointNet(3, (8, 16), 4)
    seen = []

    def keep(module, args, out):
        out.retain_grad()
        seen.append(out)

    encoder.mlp.register_forward_hook(keep)
    cloud = torch.randn(2, 10, 3)
    cloud[:, 4:] = 0.0  # a zero pad: six identical points, which tie in every channel
    pooled = encoder(cloud)
    (pooled * torch.randn_like(pooled)).sum().backward()
    features = seen[0]  # (B, P, C) per-point features, before the pool
    ties = (features == features.max(dim=1, keepdim=True).values) & (features > 0)
    assert ties.sum(dim=1).max().item() > 1  # the premise: some channel's positive maximum is held by the pad
    receiving = (features.grad != 0).sum(dim=1)  # (B, C): points whose feature got gradient, per channel
    assert receiving.max().item() == 1
