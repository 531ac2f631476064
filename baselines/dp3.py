"""DP3 (Ze et al. 2024): DDIM diffusion as DP3 codes it, with diffusers' DDIMScheduler. Simple DP3 is the same
objective with the smaller UNet (the registry's network defaults).

Training (dp3.py compute_loss): k ~ U{0..T-1}, x_k = sqrt(abar_k) x + sqrt(1 - abar_k) e (scheduler.add_noise),
the UNet predicts the clean chunk x (prediction_type 'sample') from (x_k, k), MSE over every step.
Inference: deterministic DDIM (eta 0) over `inference_steps` timesteps; NFE = inference_steps (reference 10).
"""
from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import model_validator
from pydantic.dataclasses import dataclass

from omp_bench.core.transfer import to_device
from omp_bench.core.validation import Count, Flag, NonNegativeInt, Positive
from omp_bench.methods.objective import Objective


@dataclass
class DP3Settings:
    num_train_timesteps: Count = 100
    beta_start: Positive = 1e-4  # unused by squaredcos_cap_v2, kept as DP3's yaml gives it
    beta_end: Positive = 0.02
    beta_schedule: Literal["linear", "scaled_linear", "squaredcos_cap_v2"] = "squaredcos_cap_v2"
    clip_sample: Flag = True
    set_alpha_to_one: Flag = True
    steps_offset: NonNegativeInt = 0
    prediction_type: Literal["sample", "epsilon"] = "sample"  # sample (DP3: the net predicts x_0) | epsilon
    inference_steps: Count = 10
    # diffusers' spacing of the inference timesteps. 'leading' (the reference) gives 90, 80, ..., 0 for 10 steps,
    # but the single timestep 0 for 1 step (so does 'linspace'); a one-step DP3 needs 'trailing' (timestep 99).
    timestep_spacing: Literal["leading", "trailing", "linspace"] = "leading"
    # DP3 pinned diffusers 0.11.1, whose DDIM step for prediction_type 'sample' used the x0 prediction itself as the
    # noise direction (diffusers issue #1486, fixed by PR #2094): the published DP3 rows came from that step.
    # true reproduces it (`legacy_ddim_step`); false (default) runs the correct DDIM step of today's diffusers.
    legacy_ddim: Flag = False

    @model_validator(mode="after")
    def _inference_steps_fit(self):
        if self.inference_steps > self.num_train_timesteps:
            raise ValueError(f"objective.inference_steps={self.inference_steps} must be <= "
                             f"objective.num_train_timesteps={self.num_train_timesteps}")
        if self.legacy_ddim and self.prediction_type != "sample":
            raise ValueError("objective.legacy_ddim reproduces diffusers 0.11.1's step for prediction_type 'sample' "
                             f"only (it was correct for {self.prediction_type!r}); set objective.prediction_type=sample")
        if self.timestep_spacing != "trailing" and self.inference_steps == 1:
            raise ValueError(f"dp3 inference_steps 1 with timestep_spacing {self.timestep_spacing!r} would denoise "
                             f"only at timestep 0 (never from noise); set objective.timestep_spacing=trailing")
        return self


class DP3(Objective):
    Settings = DP3Settings
    uses_r = False

    def __init__(self, settings: DP3Settings):
        super().__init__(settings)
        from diffusers import DDIMScheduler

        s = settings
        # This objective's own scheduler: set_timesteps mutates it, so it is never shared between objectives.
        self.scheduler = DDIMScheduler(num_train_timesteps=s.num_train_timesteps, beta_start=s.beta_start,
                                       beta_end=s.beta_end, beta_schedule=s.beta_schedule, clip_sample=s.clip_sample,
                                       set_alpha_to_one=s.set_alpha_to_one, steps_offset=s.steps_offset,
                                       prediction_type=s.prediction_type, timestep_spacing=s.timestep_spacing)
        self.scheduler.set_timesteps(s.inference_steps)

    @property
    def nfe(self) -> int:
        return self.settings.inference_steps

    def loss(self, net, x, cond):
        noise = torch.randn_like(x)
        k = torch.randint(0, self.settings.num_train_timesteps, (x.shape[0],), device=x.device)
        x_k = self.scheduler.add_noise(x, noise, k)
        pred = net(x_k, k, cond)
        target = x if self.settings.prediction_type == "sample" else noise
        loss = F.mse_loss(pred, target)
        return loss, {"loss": loss.detach()}

    @torch.no_grad()
    def sample(self, net, noise, cond):
        sched = self.scheduler
        sched.set_timesteps(self.settings.inference_steps)  # per call: step() reads the count set here
        # add_noise moves alphas_cumprod to the training device; sampling may run elsewhere (CPU evaluation)
        sched.alphas_cumprod = sched.alphas_cumprod.to(noise.device)
        z = noise
        # the net's timesteps copied to the device once, not once a step; the scheduler indexes with the host's
        on_device = to_device(sched.timesteps, z.device)
        for k, k_net in zip(sched.timesteps, on_device):
            pred = net(z, k_net.expand(z.shape[0]), cond)
            z = legacy_ddim_step(sched, pred, int(k)) if self.settings.legacy_ddim else sched.step(pred, k, z).prev_sample
        return z


def legacy_ddim_step(sched, x0_pred: torch.Tensor, timestep: int) -> torch.Tensor:
    """diffusers 0.11.1's deterministic (eta 0) DDIM step for prediction_type 'sample', bug included:
    prev = sqrt(abar_prev) * clip(x0_hat) + sqrt(1 - abar_prev) * x0_hat, where the correct step has the noise
    estimate (z - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t) in place of the second x0_hat (unclipped: 0.11.1 clipped
    only its copy of x0, and DP3 left use_clipped_model_output off)."""
    prev_t = timestep - sched.config.num_train_timesteps // sched.num_inference_steps
    abar_prev = sched.alphas_cumprod[prev_t] if prev_t >= 0 else sched.final_alpha_cumprod
    abar_prev = abar_prev.to(x0_pred.device, x0_pred.dtype)
    x0 = x0_pred.clamp(-1, 1) if sched.config.clip_sample else x0_pred
    return abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * x0_pred
