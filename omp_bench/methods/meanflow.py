"""MeanFlow objective (Geng et al. 2025) as MP1 and OMP use it; the core that OMP and MP1 share.

Convention (MeanFlow's, used everywhere but FlowPolicy's module): t = 0 is data x, t = 1 is noise e,
z_t = (1 - t) x + t e, v = e - x. The network predicts the average velocity u(z, r, t) over [r, t], with
u = v - (t - r) du/dt. du/dt is the total derivative along the path, either by forward-mode JVP (`derivative:
jvp`) or by a central finite difference (`derivative: dde`, OMP-DDE). One-step sampling: x = e - u(e, 0, 1).
"""
from __future__ import annotations

from typing import Annotated, Literal, get_args

import torch
from torch.autograd import forward_ad
from pydantic import Field
from pydantic.dataclasses import dataclass

from omp_bench.core import precision
from omp_bench.methods.losses import adaptive_l2, directional_alignment, dispersive
from omp_bench.core.transfer import to_device
from omp_bench.core.validation import Count, NonNegative, Positive, Probability, Real
from omp_bench.methods.objective import Objective


JvpMode = Literal["forward", "forward-nograd", "mp1"]
JVP_MODES = get_args(JvpMode)


@dataclass
class MeanFlowSettings:
    # (t, r) sampling: two logit-normal draws, t the larger; flow_ratio of the batch gets r = t (MP1 0.5)
    flow_ratio: Probability = 0.5
    time_mu: Real = -0.4
    time_sigma: Positive = 1.0
    time_scale: Positive = 1.0  # multiplier of t and r before the sinusoidal embedding
    # MP1's guidance-like target: v_hat = w v + (1 - w) u(z, t, t); w = 1 is pure MeanFlow
    guidance_w: Real = 2.0
    # du/dt
    derivative: Literal["jvp", "dde"] = "jvp"
    # forward: one forward-mode pass gives u (trained) and du/dt (detached) | forward-nograd: a no-grad
    # torch.func.jvp, then a forward with gradients (TiM's; slower, no tangent graph: less memory) | mp1: MP1's
    # code, the double-backward torch.autograd.functional.jvp with create_graph. All three: the same values
    jvp_mode: JvpMode = "forward"
    epsilon: Annotated[Real, Field(gt=0, le=0.5)] = 0.005  # DDE step
    dde_tangent: Literal["v_hat", "v"] = "v_hat"  # the direction DDE moves z along: v_hat (the JVP tangent) or v
    # the precision of DDE's two passes: fp32 = IEEE float32 whatever train.tf32 and train.amp choose for the rest of
    # the step (their difference of two nearby outputs is otherwise mostly rounding: docs/results.md); inherit =
    # the step's (the references' CUDA defaults: cuDNN convolutions in TF32)
    dde_precision: Literal["fp32", "inherit"] = "fp32"
    # loss
    # MeanFlow's exponent p of w = 1 / (d + c)^p (MP1 writes p = 1 - gamma with gamma 0.5; official MeanFlow p 1.0)
    adaptive_p: NonNegative = 0.5
    adaptive_c: Positive = 1e-3
    adaptive_reduce: Literal["mean", "sum"] = "mean"  # mean (MP1) | sum (official MeanFlow)
    lambda_disp: NonNegative = 0.5
    disp_tau: Positive = 1.0
    disp_norm: Literal["max", "dim"] = "max"  # max (MP1) | dim (original)
    lambda_da: NonNegative = 0.0
    da_reduce: Literal["chunk", "step"] = "chunk"
    eps_dir: Positive = 1e-6
    # inference
    sample_steps: Count = 1


def moving_indices(t: torch.Tensor, r: torch.Tensor, moving: torch.Tensor | None) -> torch.Tensor:
    """The indices of the samples with t > r, on t's device: from the host's mask when given (their count is then
    known without reading the device, which `nonzero` on the device would), else from t and r themselves."""
    if moving is None:
        return (t > r).nonzero(as_tuple=True)[0]
    return to_device(moving.nonzero(as_tuple=True)[0], t.device)


class MeanFlow(Objective):
    Settings = MeanFlowSettings
    renamed = {"adaptive_gamma": "adaptive_p"}  # it always held MeanFlow's p, never its gamma
    uses_r = True

    @property
    def nfe(self) -> int:
        return self.settings.sample_steps

    # -- pieces ------------------------------------------------------------------------------------------------
    def u(self, net, z, r, t, cond, return_features=False):
        """u(z, r, t | cond); t and r are (B,) and scaled before the embedding."""
        k = self.settings.time_scale
        return net(z, t * k, cond, r=r * k, return_features=return_features)

    def sample_times(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(t, r) per sample, on the host from the CPU's generator whatever the training device: the same draws on
        every device (a CPU run's stream is what it always was), and which samples move (t > r) is known without
        reading the device."""
        s = torch.sigmoid(torch.randn(batch, 2) * self.settings.time_sigma + self.settings.time_mu)
        t, r = s.max(dim=1).values, s.min(dim=1).values
        r = torch.where(torch.rand(batch) < self.settings.flow_ratio, t, r)
        return t, r

    def u_and_dudt(self, net, z, r, t, cond, tangent):
        """u(z, r, t | cond) with its graph, and the total derivative du/dt along (dz, dr, dt) = (tangent, 0, 1)
        without one, from ONE forward-mode pass (torch.autograd.forward_ad dual numbers): the primal is the u that is
        trained, the tangent enters the detached target. One pass reads the weights once; at the paper size a step
        is bound by reading them, so this costs about a forward more than plain training, where a no-grad JVP plus a
        separate forward with gradients cost two (and torch.func's wrappers added per-op overhead on top)."""
        with forward_ad.dual_level():
            out, feats = self.u(net, forward_ad.make_dual(z, tangent), r,
                                forward_ad.make_dual(t, torch.ones_like(t)), cond, return_features=True)
            u, d = forward_ad.unpack_dual(out)
            feats = [forward_ad.unpack_dual(f).primal for f in feats]
        # the tangent's own graph (it is differentiable in the weights) is never used: dropped here
        return u, d.detach().to(z.dtype), feats

    def dudt(self, net, z, r, t, cond, tangent):
        """du/dt along (dz, dr, dt) = (tangent, 0, 1) without a graph (it enters a detached target), in its own
        passes: by a no-grad torch.func.jvp (jvp_mode forward-nograd, and forward on a compiled UNet, see
        `one_pass_jvp`) or by a central difference of step epsilon, clamped to [0, 1] (OMP-DDE)."""
        cond = cond.detach()
        if self.settings.derivative == "jvp":
            def fn(z_, t_):
                return self.u(net, z_, r, t_, cond)

            with torch.no_grad():
                return torch.func.jvp(fn, (z, t), (tangent, torch.ones_like(t)))[1]
        eps = self.settings.epsilon
        ieee = self.settings.dde_precision == "fp32"
        with torch.no_grad(), precision.ieee_float32(z.device.type, enabled=ieee):
            if ieee:  # the condition and guidance's u(z, t, t) may come from bf16 autocast
                z, tangent, cond = precision.at_least_float32(z, tangent, cond)
            t_hi, t_lo = (t + eps).clamp(max=1.0), (t - eps).clamp(min=0.0)
            view = (-1,) + (1,) * (z.dim() - 1)
            z_hi = z + (t_hi - t).view(view) * tangent
            z_lo = z + (t_lo - t).view(view) * tangent
            # both ends in one pass over twice the batch: the network's every sample is computed on its own (per-
            # sample GroupNorm, no batch statistics), and one pass of 2n costs less than two of n where the
            # operators' fixed costs weigh (on the CPU's small networks: 22 ms against 2 x 15, docs/results.md)
            n = z.shape[0]
            ends = self.u(net, torch.cat([z_hi, z_lo]), torch.cat([r, r]), torch.cat([t_hi, t_lo]),
                          torch.cat([cond, cond]))
            return (ends[:n] - ends[n:]) / (t_hi - t_lo).view(view)

    def one_pass_jvp(self, net) -> bool:
        """OMP-JVP's u and du/dt from one forward-mode pass: yes, except on a torch.compile'd UNet, whose compiled
        graphs have no forward-mode rule for dual numbers (NotImplementedError) while torch.func.jvp traces through
        them; there the two-pass form (no-grad JVP, then a forward with gradients) runs, same values."""
        return (self.settings.derivative == "jvp" and self.settings.jvp_mode == "forward"
                and getattr(net, "_compiled_call_impl", None) is None)

    def target(self, net, z, r, t, cond, v, moving=None):
        """The detached regression target u_tgt = v_hat - (t - r) du/dt, plus u itself (with gradient) and the
        features of the gradient-carrying pass (for the dispersive loss). `moving`: the host's mask of t > r, where
        the times were drawn there (`sample_times`); None finds it from t and r (one read of the device)."""
        view = (-1,) + (1,) * (z.dim() - 1)
        if self.settings.guidance_w != 1.0:
            with torch.no_grad():
                u_tt = self.u(net, z, t, t, cond.detach())
            v_hat = self.settings.guidance_w * v + (1.0 - self.settings.guidance_w) * u_tt
        else:
            v_hat = v
        h = (t - r).clamp(0.0, 1.0).view(view)
        u, d, feats = self.u_with_derivative(net, z, r, t, cond, v, v_hat, moving)
        return u, (v_hat - h * d).detach(), feats

    def u_with_derivative(self, net, z, r, t, cond, v, v_hat, moving=None):
        """(u with its graph, du/dt, the features of u's pass) by the configured form: MP1's double backward, one
        forward-mode pass, or u's own forward beside the derivative's passes on the moving samples only (samples
        with r = t have (t - r) = 0: their derivative is never used)."""
        if self.settings.derivative == "jvp" and self.settings.jvp_mode == "mp1":
            # MP1's code: double-backward JVP whose primal output is the u that is trained (its graph is kept).
            captured = {}

            def fn(z_, r_, t_):
                out, feats = self.u(net, z_, r_, t_, cond, return_features=True)
                captured["features"] = feats
                return out

            u, d = torch.autograd.functional.jvp(fn, (z, r, t), (v_hat, torch.zeros_like(r), torch.ones_like(t)),
                                                 create_graph=True)
            return u, d, captured["features"]
        if self.one_pass_jvp(net):
            u, d, feats = self.u_and_dudt(net, z, r, t, cond, v_hat)
            view = (-1,) + (1,) * (z.dim() - 1)
            # a non-finite tangent where h = 0 stays out
            return u, torch.where((t > r).view(view), d, 0.0), feats
        tangent = v_hat if self.settings.dde_tangent == "v_hat" or self.settings.derivative == "jvp" else v
        d = torch.zeros_like(z)
        idx = moving_indices(t, r, moving)
        if len(idx):
            # .to: under bf16 autocast the network's output may be bf16 while z (and so d) is float32
            d[idx] = self.dudt(net, z[idx], r[idx], t[idx], cond[idx], tangent[idx]).to(d.dtype)
        u, feats = self.u(net, z, r, t, cond, return_features=True)
        return u, d, feats

    # -- objective ---------------------------------------------------------------------------------------------
    def loss(self, net, x, cond):
        s = self.settings
        e = torch.randn_like(x)
        t_host, r_host = self.sample_times(x.shape[0])
        t, r = to_device(t_host, x.device), to_device(r_host, x.device)
        view = (-1,) + (1,) * (x.dim() - 1)
        z = (1 - t.view(view)) * x + t.view(view) * e
        v = e - x
        u, u_tgt, feats = self.target(net, z, r, t, cond, v, moving=t_host > r_host)
        l_mse = adaptive_l2(u - u_tgt, s.adaptive_p, s.adaptive_c, s.adaptive_reduce)
        total = l_mse
        metrics = {"loss_mse": l_mse.detach()}  # device tensors: the step reads them with its own check
        if s.lambda_disp:
            l_disp = dispersive(feats, s.disp_tau, s.disp_norm)
            total = total + s.lambda_disp * l_disp
            metrics["loss_disp"] = l_disp.detach()
        if s.lambda_da:
            l_da = directional_alignment(u, v, s.eps_dir, s.da_reduce)
            total = total + s.lambda_da * l_da
            metrics["loss_da"] = l_da.detach()
        metrics["loss"] = total.detach()
        return total, metrics

    @torch.no_grad()
    def sample(self, net, noise, cond):
        """k-step average-velocity sampler on linspace(1, 0, k + 1); k = 1 is x = e - u(e, 0, 1)."""
        z = noise
        times = torch.linspace(1.0, 0.0, self.settings.sample_steps + 1, device=noise.device)
        for t_, r_ in zip(times[:-1], times[1:]):
            t = t_.expand(z.shape[0])
            r = r_.expand(z.shape[0])
            z = z - (t_ - r_) * self.u(net, z, r, t, cond)
        return z
