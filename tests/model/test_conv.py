"""The unfold convolution's own derivative rules against torch's conv1d: forward mode (torch.func.jvp), backward
and double backward (MP1's create_graph JVP), in float64 so that a wrong rule cannot hide in rounding."""
import pytest
import torch
import torch.nn.functional as F

from omp_bench.model.conv import UnfoldConvFunction

SHAPES = [(5, 2), (3, 1), (1, 0)]  # (kernel, padding) as the UNet uses them


def _inputs(k, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, 6, 7, generator=g, dtype=torch.float64)
    w = torch.randn(4, 6, k, generator=g, dtype=torch.float64)
    b = torch.randn(4, generator=g, dtype=torch.float64)
    return x, w, b


@pytest.mark.parametrize("k,pad", SHAPES)
def test_unfold_conv_jvp_equals_torch_conv1d_jvp(k, pad):
    x, w, b = _inputs(k)
    dx, dw, db = _inputs(k, seed=1)

    def ours(x_, w_, b_):
        return UnfoldConvFunction.apply(x_, w_, b_, pad)

    def torchs(x_, w_, b_):
        return F.conv1d(x_, w_, b_, padding=pad)

    # the tangent of the input alone (what MeanFlow's du/dt uses: the weights carry no tangent) ...
    y1, t1 = torch.func.jvp(lambda x_: ours(x_, w, b), (x,), (dx,))
    y2, t2 = torch.func.jvp(lambda x_: torchs(x_, w, b), (x,), (dx,))
    torch.testing.assert_close(y1, y2)
    torch.testing.assert_close(t1, t2)
    # ... and of input, weight and bias together
    _, t1 = torch.func.jvp(ours, (x, w, b), (dx, dw, db))
    _, t2 = torch.func.jvp(torchs, (x, w, b), (dx, dw, db))
    torch.testing.assert_close(t1, t2)


@pytest.mark.parametrize("k,pad", SHAPES)
def test_unfold_conv_module_loads_a_conv1d_state_and_equals_it_in_values_and_gradients(k, pad):
    """The module the UNet uses: nn.Conv1d's state dict (so either conv_impl reads the other's checkpoints), and
    the same output and gradients of input, weight and bias (the tests moved here from test_profiling.py)."""
    from omp_bench.model.conv import UnfoldConv1d

    ref = torch.nn.Conv1d(6, 4, k, padding=pad).double()
    ours = UnfoldConv1d(6, 4, k, padding=pad).double()
    ours.load_state_dict(ref.state_dict())
    x1 = _inputs(k)[0].requires_grad_()
    x2 = x1.detach().clone().requires_grad_()
    y1, y2 = ref(x1), ours(x2)
    torch.testing.assert_close(y2, y1)
    g = torch.randn_like(y1)
    y1.backward(g)
    y2.backward(g)
    for a, b in ((x2.grad, x1.grad), (ours.weight.grad, ref.weight.grad), (ours.bias.grad, ref.bias.grad)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("k,pad", SHAPES)
def test_unfold_conv_backward_and_double_backward_are_exact(k, pad):
    x, w, b = (t.requires_grad_() for t in _inputs(k))
    fn = lambda x_, w_, b_: UnfoldConvFunction.apply(x_, w_, b_, pad)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x, w, b))
    assert torch.autograd.gradgradcheck(fn, (x, w, b))


def test_unfold_conv_double_backward_jvp_equals_torch_conv1d():
    """MP1's derivative: autograd.functional.jvp with create_graph (two backward passes), then a gradient of it."""
    x, w, b = _inputs(5)
    dx = _inputs(5, seed=1)[0]
    grads = []
    for conv in (lambda x_, w_: UnfoldConvFunction.apply(x_, w_, b, 2), lambda x_, w_: F.conv1d(x_, w_, b, padding=2)):
        w_ = w.clone().requires_grad_()
        _, tangent = torch.autograd.functional.jvp(lambda x_: torch.tanh(conv(x_, w_)), (x,), (dx,),
                                                   create_graph=True)
        (gw,) = torch.autograd.grad(tangent.square().sum(), w_)
        grads.append((tangent.detach(), gw))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])


@pytest.mark.parametrize("transposed", [False, True])
def test_down_and_upsampling_conv_rules_equal_torchs(transposed):
    """The UNet's stride-2 conv and transposed conv through ConvolutionFunction: jvp, backward, double backward."""
    from omp_bench.model.conv import ConvolutionFunction

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 4, 6, generator=g, dtype=torch.float64)
    shape = (4, 4, 4) if transposed else (4, 4, 3)
    w = torch.randn(*shape, generator=g, dtype=torch.float64)
    b = torch.randn(4, generator=g, dtype=torch.float64)
    stride, pad = 2, 1

    def ours(x_, w_, b_):
        return ConvolutionFunction.apply(x_, w_, b_, stride, pad, transposed, 0)

    def torchs(x_, w_, b_):
        fn = F.conv_transpose1d if transposed else F.conv1d
        return fn(x_, w_, b_, stride=stride, padding=pad)

    dx, dw, db = torch.randn_like(x), torch.randn_like(w), torch.randn_like(b)
    torch.testing.assert_close(ours(x, w, b), torchs(x, w, b))
    for primals, tangents in (((x,), (dx,)), ((x, w, b), (dx, dw, db))):
        def bind(fn):
            return (lambda x_: fn(x_, w, b)) if len(primals) == 1 else fn

        torch.testing.assert_close(torch.func.jvp(bind(ours), primals, tangents)[1],
                                   torch.func.jvp(bind(torchs), primals, tangents)[1])
    args = tuple(t.clone().requires_grad_() for t in (x, w, b))
    assert torch.autograd.gradcheck(ours, args)
    assert torch.autograd.gradgradcheck(ours, args)


def test_unet_convs_under_torch_func_jvp_use_their_rule_and_equal_torchs():
    """The modules pick the explicit Functions inside torch.func.jvp and plain autograd outside; both agree."""
    from omp_bench.model.conv import Downsample1d, UnfoldConv1d, Upsample1d

    torch.manual_seed(0)
    x, dx = torch.randn(2, 8, 8, dtype=torch.float64), torch.randn(2, 8, 8, dtype=torch.float64)
    for ours, ref in ((UnfoldConv1d(8, 6, 5, padding=2), torch.nn.Conv1d(8, 6, 5, padding=2)),
                      (Downsample1d(8, 8, 3, 2, 1), torch.nn.Conv1d(8, 8, 3, 2, 1)),
                      (Upsample1d(8, 8, 4, 2, 1), torch.nn.ConvTranspose1d(8, 8, 4, 2, 1))):
        ours, ref = ours.double(), ref.double()
        ref.load_state_dict(ours.state_dict())
        torch.testing.assert_close(ours(x), ref(x))
        torch.testing.assert_close(torch.func.jvp(ours, (x,), (dx,))[1], torch.func.jvp(ref, (x,), (dx,))[1])
        torch.testing.assert_close(_dual_tangent(ours, x, dx), _dual_tangent(ref, x, dx))


def _dual_tangent(module, x, dx):
    from torch.autograd import forward_ad

    with forward_ad.dual_level():
        return forward_ad.unpack_dual(module(forward_ad.make_dual(x, dx))).tangent


def test_the_explicit_functions_are_chosen_under_either_forward_mode(monkeypatch):
    """Inside torch.func.jvp and inside a forward_ad dual level (OMP-JVP's one pass) the unfold conv goes through
    UnfoldConvFunction (whose rule avoids a copy of the weight per sample), outside both through plain autograd."""
    from torch.autograd import forward_ad

    from omp_bench.model import conv

    calls = []
    real = conv.UnfoldConvFunction.apply
    monkeypatch.setattr(conv.UnfoldConvFunction, "apply", lambda *a: calls.append(1) or real(*a))
    layer, x = conv.UnfoldConv1d(4, 4, 3, padding=1), torch.randn(2, 4, 6)
    layer(x)
    assert not calls
    torch.func.jvp(layer, (x,), (x,))
    under_func = len(calls)
    assert under_func >= 1
    with forward_ad.dual_level():
        layer(forward_ad.make_dual(x, x))
    assert len(calls) > under_func
    layer(x)  # and plain autograd again once the dual level is left
    assert len(calls) == under_func + 1
