"""FlowPolicy (Zhang et al. 2025): consistency flow matching (Consistency-FM) with one-step inference.

FlowPolicy's own time convention, kept inside this module only: x_t = t a + (1 - t) n, so t = 0 is noise n and
t = 1 is the action a; the UNet predicts a velocity v(x_t, t) and receives t * 99 (`time_scale`). Training
(flowpolicy.py compute_loss): t ~ U(eps, 1), r = min(t + delta, 1); s(t) is the end of t's segment; both times are
projected to s by one Euler step, f_t = x_t + (s - t) v(x_t, t) and f_r = x_r + (s - r) v(x_r, r) (the exact point
x_s when r reaches `boundary`), and the loss is mean_b[mean (f_t - f_r)^2 + alpha * mask * mean (v_t - v_r)^2].
Inference: Euler steps from t = eps; one step is a = n + v(n, eps).
"""
from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from pydantic.dataclasses import dataclass

from omp_bench.core.validation import Count, Flag, NonNegative, Positive, Probability, Real
from omp_bench.methods.objective import Objective


@dataclass
class FlowPolicySettings:
    eps: Annotated[Real, Field(gt=0, lt=1)] = 1e-2  # smallest training time; the (first) inference time
    delta: Annotated[Real, Field(gt=0, lt=1)] = 1e-2  # r = t + delta
    num_segments: Count = 2  # segments of [0, 1] whose ends both times are projected to
    boundary: Probability = 1.0  # f_r is the exact path point x_s once r >= boundary (0: always)
    alpha: NonNegative = 1e-5  # weight of the velocity-consistency term
    # FlowPolicy computes v_r with gradient; Consistency-FM's own losses.py under no_grad (set true for that)
    stopgrad_vr: Flag = False
    time_scale: Positive = 99.0  # the UNet receives t * time_scale
    inference_steps: Count = 1


class FlowPolicy(Objective):
    Settings = FlowPolicySettings
    uses_r = False

    @property
    def nfe(self) -> int:
        return self.settings.inference_steps

    def v(self, net, x, t, cond):
        return net(x, t * self.settings.time_scale, cond)

    def segment_ends(self, t: torch.Tensor) -> torch.Tensor:
        """End of the segment holding t: segments[clamp(searchsorted(linspace(0, 1, K + 1), t), min=1)]; with
        side='left' a t on a segment end belongs to the segment it closes."""
        segments = torch.linspace(0.0, 1.0, self.settings.num_segments + 1, device=t.device)
        return segments[torch.searchsorted(segments, t, side="left").clamp(min=1)]

    def loss(self, net, x, cond):
        s = self.settings
        b = x.shape[0]
        view = (-1,) + (1,) * (x.dim() - 1)
        noise = torch.randn_like(x)
        t = torch.rand(b, device=x.device) * (1.0 - s.eps) + s.eps
        r = (t + s.delta).clamp(max=1.0)
        end = self.segment_ends(t)
        tv, rv, ev = t.view(view), r.view(view), end.view(view)
        x_t = tv * x + (1.0 - tv) * noise
        x_r = rv * x + (1.0 - rv) * noise
        x_end = ev * x + (1.0 - ev) * noise

        v_t = self.v(net, x_t, t, cond)
        if s.stopgrad_vr:
            with torch.no_grad():
                v_r = self.v(net, x_r, r, cond)
        else:
            v_r = self.v(net, x_r, r, cond)
        v_r = torch.nan_to_num(v_r)

        f_t = x_t + (ev - tv) * v_t
        if s.boundary == 0:
            f_r = x_end
        else:
            f_r = torch.where(rv < s.boundary, x_r + (ev - rv) * v_r, x_end)
        loss_f = (f_t - f_r).pow(2).flatten(1).mean(1)
        if s.boundary == 0:
            loss_v = torch.zeros_like(loss_f)
        else:
            # The reference masks with t < boundary (not r): at the defaults the two agree, because r reaches 1
            # only when t >= 0.99, where s - t <= 0.01 already fails the far-from-the-end test.
            far = (end - t) > 1.01 * s.delta
            mask = ((t < s.boundary) & far).to(x.dtype)
            loss_v = mask * (v_t - v_r).pow(2).flatten(1).mean(1)
        total = (loss_f + s.alpha * loss_v).mean()
        return total, {"loss": total.detach(), "loss_f": loss_f.detach().mean(), "loss_v": loss_v.detach().mean()}

    @torch.no_grad()
    def sample(self, net, noise, cond):
        """Euler steps on t_i = eps + i (1 - eps) / N with dt = 1 / N (FlowPolicy's sampler, sigma 0)."""
        n = self.settings.inference_steps
        z = noise
        for i in range(n):
            t = torch.full((z.shape[0],), i / n * (1.0 - self.settings.eps) + self.settings.eps, device=z.device)
            z = z + self.v(net, z, t, cond) / n
        return z
