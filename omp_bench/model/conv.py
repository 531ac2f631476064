"""Conv1d written as pad + unfold + matmul, with its own forward-mode (JVP) rule.

At the UNet's sequence lengths (4 to 16) on CPU, `convolution_backward` dominates a training step; the same
convolution as an unfold and one matmul was measured 3.5x faster on the DP3-sized network's step. The module keeps
nn.Conv1d's parameters and state-dict keys, so checkpoints are interchangeable between the two forms.

Forward mode: left to autograd's own rules, `torch.func.jvp` of the unfold form cost 38x a forward at the paper
size (the profiler: under forward AD `matmul(weight_2d, cols_3d)` no longer folds into one matmul; it expands the
weight over the batch, a copy of every weight per sample, then a bmm). A convolution is linear in its input, so
`UnfoldConvFunction.jvp` states the tangent as the same convolution of the tangent (plus the weight's and bias's
terms when they carry tangents), which costs one more forward.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd import forward_ad
from torch import nn


def _columns(x: torch.Tensor, k: int, pad: int) -> torch.Tensor:
    """(B, C_in, L) -> (C_in * k, B * L_out), built from k shifted slices of the padded input: their backward is a
    cheap sum of slices, where Tensor.unfold's strided-view backward was slower than the convolution itself. The
    (C_in, k) order is the weight's own layout, so the weight enters the matmul as a free view (a permuted copy of
    a 255 M-parameter net's weights per call cost more than the convolutions)."""
    if k == 1:
        return x.transpose(0, 1).flatten(1, 2)
    xp = F.pad(x, (pad, pad)).transpose(0, 1)  # (C_in, B, L + 2 pad)
    length = xp.shape[2] - k + 1
    return torch.stack([xp[:, :, i:i + length] for i in range(k)], dim=1).flatten(0, 1).flatten(1, 2)


def _conv(x: torch.Tensor, weight: torch.Tensor, pad: int) -> torch.Tensor:
    """The convolution without bias, as one 2-D matmul over the batch and positions together. A 2-D mm, not a
    broadcast matmul: under forward AD a (C_out, K) @ (B, K, L) matmul expands the weight over the batch."""
    out_ch, _, k = weight.shape
    b = x.shape[0]
    y = torch.mm(weight.reshape(out_ch, -1), _columns(x, k, pad))  # (C_out, B * L_out)
    return y.unflatten(1, (b, -1)).transpose(0, 1)


def _conv_batched(x: torch.Tensor, weight: torch.Tensor, pad: int) -> torch.Tensor:
    """The same convolution as a (C_out, C_in * k) @ (B, C_in * k, L_out) matmul, for plain autograd: its backward
    and double backward measured about 10% faster than `_conv`'s (MP1's step 5.5 against 6.2 s at the paper size);
    under forward AD it expands the weight over the batch, hence `UnfoldConvFunction` there."""
    out_ch, _, k = weight.shape
    if k == 1:
        return torch.matmul(weight[:, :, 0], x)
    xp = F.pad(x, (pad, pad))
    length = xp.shape[2] - k + 1
    cols = torch.stack([xp[:, :, i:i + length] for i in range(k)], dim=2).flatten(1, 2)
    return torch.matmul(weight.reshape(out_ch, -1), cols)


def _channels_first(grad_y: torch.Tensor) -> torch.Tensor:
    """(B, C_out, L_out) -> (C_out, B * L_out), the layout `_conv`'s matmul produced."""
    return grad_y.transpose(0, 1).flatten(1, 2)


def _conv_input_grad(grad_y: torch.Tensor, weight: torch.Tensor, pad: int, length: int) -> torch.Tensor:
    """d loss / d x of `_conv`: the weight's transpose applied to grad_y, folded back over the k shifts."""
    out_ch, in_ch, k = weight.shape
    b = grad_y.shape[0]
    grad_cols = torch.mm(weight.reshape(out_ch, -1).t(), _channels_first(grad_y))  # (C_in * k, B * L_out)
    grad_cols = grad_cols.unflatten(1, (b, -1))  # (C_in * k, B, L_out)
    if k > 1:
        grad_cols = grad_cols.unflatten(0, (in_ch, k))
        padded = length + 2 * pad
        l_out = grad_y.shape[2]
        # shift i of the columns read xp[:, :, i:i + L_out]: its gradient lands there
        grad_xp = sum(F.pad(grad_cols[:, i], (i, padded - l_out - i)) for i in range(k))
        grad_cols = grad_xp[:, :, pad:pad + length]
    return grad_cols.transpose(0, 1)


def _conv_weight_grad(grad_y: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, pad: int) -> torch.Tensor:
    k = weight.shape[2]
    return torch.mm(_channels_first(grad_y), _columns(x, k, pad).t()).reshape(weight.shape)


class UnfoldConvFunction(torch.autograd.Function):
    """y = conv1d(x, weight, bias, padding) with explicit backward (written in differentiable ops, so double
    backward, as MP1's create_graph JVP needs, works) and an explicit forward-mode rule."""

    @staticmethod
    def forward(x, weight, bias, pad):
        y = _conv(x, weight, pad)
        return y if bias is None else y + bias[None, :, None]

    @staticmethod
    def setup_context(ctx, inputs, output):
        x, weight, bias, pad = inputs
        ctx.pad = pad
        ctx.has_bias = bias is not None
        ctx.out_dtype = output.dtype  # the tangent's dtype (under autocast the matmul ran in bf16)
        ctx.save_for_backward(x, weight)
        ctx.save_for_forward(x, weight)
        # tangents that were never defined (the weight's and bias's under torch.func.jvp over the input) arrive as
        # None rather than as zero tensors of the weight's size, which cost two dead matmuls per layer
        ctx.set_materialize_grads(False)

    @staticmethod
    def backward(ctx, grad_y):
        x, weight = ctx.saved_tensors
        if grad_y is None:
            return None, None, None, None
        # under autocast the forward ran in bf16 while x and the weight were saved as given (e.g. float32);
        # backward runs outside autocast, so bring them to grad_y's dtype (autograd casts the returned grads back)
        x, weight = x.to(grad_y.dtype), weight.to(grad_y.dtype)
        grad_x = _conv_input_grad(grad_y, weight, ctx.pad, x.shape[2]) if ctx.needs_input_grad[0] else None
        grad_w = _conv_weight_grad(grad_y, x, weight, ctx.pad) if ctx.needs_input_grad[1] else None
        grad_b = grad_y.sum(dim=(0, 2)) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b, None

    @staticmethod
    def jvp(ctx, dx, dweight, dbias, _):
        # linear in x, in the weight and in the bias: each tangent passes through the same convolution
        x, weight = ctx.saved_tensors
        terms = []
        if dx is not None:
            terms.append(_conv(dx, weight.to(dx.dtype), ctx.pad))
        if dweight is not None:
            terms.append(_conv(x.to(dweight.dtype), dweight, ctx.pad))
        length = x.shape[2] + 2 * ctx.pad - weight.shape[2] + 1
        dy = sum(terms) if terms else x.new_zeros(x.shape[0], weight.shape[0], length)
        if dbias is not None:
            dy = dy + dbias[None, :, None]
        return dy.to(ctx.out_dtype)


def under_transform() -> bool:
    """Forward-mode AD is on: a dual level of torch.autograd.forward_ad (MeanFlow's du/dt) or a torch.func
    transform (torch.func.jvp). Outside both, autograd's own rules for the batched-matmul form measured faster in
    backward and double backward (OMP-DDE, MP1), so the explicit Functions are used only where their forward-mode
    rule matters."""
    if getattr(forward_ad, "_current_level", -1) >= 0:
        return True
    level = getattr(torch._C._functorch, "maybe_current_level", None)
    return True if level is None else level() is not None


class UnfoldConv1d(nn.Conv1d):
    """Drop-in nn.Conv1d (stride 1, dilation 1, groups 1, zero padding) computed as one matmul over the unfolded
    input: by `UnfoldConvFunction` under torch.func.jvp, by the same matmul under plain autograd otherwise."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, C_in, L)
        if under_transform():
            return UnfoldConvFunction.apply(x, self.weight, self.bias, self.padding[0])
        y = _conv_batched(x, self.weight, self.padding[0])
        return y if self.bias is None else y + self.bias[None, :, None]


class ConvolutionFunction(torch.autograd.Function):
    """aten.convolution (strided or transposed, as the UNet's down- and up-sampling use it) with an explicit
    forward-mode rule: the tangent is the same convolution of the tangent. Left to autograd, the tangent of these
    two layers went through a slower convolution path than their primal (mkldnn), about 2.5x its time."""

    @staticmethod
    def forward(x, weight, bias, stride, padding, transposed, output_padding):
        return torch.ops.aten.convolution(x, weight, bias, [stride], [padding], [1], transposed, [output_padding], 1)

    @staticmethod
    def setup_context(ctx, inputs, output):
        x, weight, bias, stride, padding, transposed, output_padding = inputs
        ctx.args = ([stride], [padding], [1], transposed, [output_padding], 1)
        ctx.bias_sizes = None if bias is None else list(bias.shape)
        ctx.out_dtype = output.dtype
        ctx.save_for_backward(x, weight)
        ctx.save_for_forward(x, weight)
        ctx.set_materialize_grads(False)

    @staticmethod
    def backward(ctx, grad_y):
        if grad_y is None:
            return (None,) * 7
        x, weight = ctx.saved_tensors
        x, weight = x.to(grad_y.dtype), weight.to(grad_y.dtype)
        mask = [ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.bias_sizes is not None and
                ctx.needs_input_grad[2]]
        # convolution_backward has its own derivative, so MP1's double backward goes through it
        gx, gw, gb = torch.ops.aten.convolution_backward(grad_y, x, weight, ctx.bias_sizes, *ctx.args, mask)
        return gx, gw, gb, None, None, None, None

    @staticmethod
    def jvp(ctx, dx, dweight, dbias, *_):
        x, weight = ctx.saved_tensors
        terms = []
        if dx is not None:
            terms.append(torch.ops.aten.convolution(dx, weight.to(dx.dtype), None, *ctx.args))
        if dweight is not None:
            terms.append(torch.ops.aten.convolution(x.to(dweight.dtype), dweight, None, *ctx.args))
        if dbias is not None:
            terms.append(dbias[None, :, None])
        if not terms:
            return None
        return sum(terms).to(ctx.out_dtype)


class Downsample1d(nn.Conv1d):
    """nn.Conv1d (the UNet's stride-2 down-sampling) through `ConvolutionFunction`; same parameters and keys."""

    def forward(self, x):
        if not under_transform():
            return super().forward(x)
        return ConvolutionFunction.apply(x, self.weight, self.bias, self.stride[0], self.padding[0], False, 0)


class Upsample1d(nn.ConvTranspose1d):
    """nn.ConvTranspose1d (the UNet's up-sampling) through `ConvolutionFunction`; same parameters and keys."""

    def forward(self, x, output_size=None):
        if not under_transform():
            return super().forward(x, output_size)
        return ConvolutionFunction.apply(x, self.weight, self.bias, self.stride[0], self.padding[0], True,
                                         self.output_padding[0])


def conv1d(impl: str, in_ch: int, out_ch: int, kernel: int, padding: int = 0) -> nn.Conv1d:
    """The convolution the UNet uses for its stride-1 layers, by implementation name ('torch' or 'unfold')."""
    if impl == "unfold":
        return UnfoldConv1d(in_ch, out_ch, kernel, padding=padding)
    if impl == "torch":
        return nn.Conv1d(in_ch, out_ch, kernel, padding=padding)
    raise ValueError(f"unknown conv_impl {impl!r}; allowed: torch, unfold, auto")


def downsample(impl: str, ch: int) -> nn.Conv1d:
    """The UNet's stride-2 down-sampling conv (kernel 3, padding 1)."""
    return Downsample1d(ch, ch, 3, 2, 1) if impl == "unfold" else nn.Conv1d(ch, ch, 3, 2, 1)


def upsample(impl: str, ch: int) -> nn.ConvTranspose1d:
    """The UNet's up-sampling transposed conv (kernel 4, stride 2, padding 1)."""
    return Upsample1d(ch, ch, 4, 2, 1) if impl == "unfold" else nn.ConvTranspose1d(ch, ch, 4, 2, 1)


def resolve_conv_impl(impl: str, device: str | torch.device) -> str:
    """'auto' picks the form measured faster on the device: unfold on CPU, cuDNN's nn.Conv1d on CUDA."""
    if impl != "auto":
        return impl
    return "torch" if torch.device(device).type == "cuda" else "unfold"
