"""The PointNet encoder pools as DP3's does (torch.max over points), and its pooled-points backward computes the
weight gradients of its every-point backward."""
import pytest
import torch

from omp_bench.model.pointnet import PointNet, resolve_pointnet_backward

FORMS = ("all-points", "pooled-points")


def padded_cloud(batch: int = 2, points: int = 10) -> torch.Tensor:
    torch.manual_seed(1)
    cloud = torch.randn(batch, points, 3)
    cloud[:, 4:] = 0.0  # a zero pad: six identical points, which tie in every channel
    return cloud


@pytest.mark.parametrize("form", FORMS)
def test_each_channels_gradient_reaches_one_of_the_tied_points(form):
    """DP3's torch.max(x, 1)[0] sends a channel's gradient to one point: of the zero pad's six identical points only
    the first (torch.max's pick) gets any; amax would split each tied channel's gradient among all six."""
    torch.manual_seed(0)
    encoder = PointNet(3, (8, 16), 4, backward=form)
    cloud = padded_cloud().requires_grad_(True)
    with torch.no_grad():  # the premise: in some cloud, some channel's positive maximum is held by the pad
        features = encoder.mlp(cloud)
        held = ((features[:, 4:] == features.max(dim=1, keepdim=True).values) & (features[:, 4:] > 0))
        held = held.any(dim=2).any(dim=1)  # (B,)
    assert held.any()
    pooled = encoder(cloud)
    (pooled * torch.randn_like(pooled)).sum().backward()
    pad_grad = cloud.grad[:, 4:].abs().sum(dim=2)  # (B, 6)
    assert (pad_grad[held, 0] > 0).all()
    assert (pad_grad[:, 1:] == 0).all()


def test_pooled_points_backward_gives_the_every_point_gradients():
    """The same encoder weights, the same clouds (one with a tied pad): the forward is equal bit for bit, and every
    weight gradient equal to float rounding. A backward that dropped a picked point, or sent a channel's gradient
    to the wrong point, would differ by the size of the gradient itself."""
    torch.manual_seed(0)
    dense = PointNet(3, (16, 32, 64), 8, backward="all-points")
    sparse = PointNet(3, (16, 32, 64), 8, backward="pooled-points")
    sparse.load_state_dict(dense.state_dict())
    cloud = torch.cat([padded_cloud(3, 40), torch.randn(3, 40, 3)])
    weights = torch.randn(6, 8)
    outs, grads = [], []
    for encoder in (dense, sparse):
        out = encoder(cloud)
        (out * weights).sum().backward()
        outs.append(out.detach())
        grads.append({name: p.grad for name, p in encoder.named_parameters()})
    assert torch.equal(outs[0], outs[1])
    for name, g in grads[0].items():
        assert g.abs().max() > 0, name  # every weight takes part
        torch.testing.assert_close(grads[1][name], g, rtol=1e-5, atol=1e-6, msg=name)


def test_pooled_points_backward_is_used_only_with_a_graph():
    """Under no_grad (evaluation, export) both forms run the one plain pass."""
    torch.manual_seed(0)
    encoder = PointNet(3, (8, 16), 4, backward="pooled-points")
    calls = []
    encoder.mlp[0].register_forward_hook(lambda m, a, out: calls.append(a[0].shape[0] * a[0].shape[1]
                                                                       if a[0].dim() == 3 else a[0].shape[0]))
    with torch.no_grad():
        encoder(padded_cloud())
    assert calls == [20]  # one pass over the 2 x 10 points
    calls.clear()
    encoder(padded_cloud()).sum().backward()
    assert calls[0] == 20 and len(calls) == 2 and calls[1] < 20  # the whole cloud, then the picked points


def test_auto_is_pooled_points_on_the_cpu_and_every_point_elsewhere():
    assert resolve_pointnet_backward("auto", "cpu") == "pooled-points"
    assert resolve_pointnet_backward("auto", "cuda") == "all-points"
    assert resolve_pointnet_backward("all-points", "cpu") == "all-points"
