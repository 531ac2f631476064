"""A method from outside omp-bench, for the plugin tests (tests/methods/test_plugins.py): plain flow matching as
a user's own package would write it, plus objectives that each break one part of the contract.

It is not imported by omp-bench: the tests put this folder on sys.path (or make it the working directory), and
declare `toy-flow` through a `.dist-info` entry point, as an installed distribution would.
"""
from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from pydantic.dataclasses import dataclass

from omp_bench.core.validation import Count
from omp_bench.methods.objective import Objective


@dataclass
class ToyFlowSettings:
    sample_steps: Count = 2  # Euler steps at inference = NFE


class ToyFlow(Objective):
    """Flow matching (rectified flow), a few Euler steps: the plugin tests' own method."""

    Settings = ToyFlowSettings
    uses_r = False

    @property
    def nfe(self) -> int:
        return self.settings.sample_steps

    def loss(self, net, x, cond):
        e = torch.randn_like(x)
        t = torch.rand(x.shape[0], device=x.device)
        z = (1 - t.view(-1, 1, 1)) * x + t.view(-1, 1, 1) * e
        loss = F.mse_loss(net(z, t, cond), e - x)
        return loss, {"loss": loss.detach()}

    @torch.no_grad()
    def sample(self, net, noise, cond):
        z, k = noise, self.settings.sample_steps
        for i in range(k, 0, -1):
            t = torch.full((z.shape[0],), i / k, device=z.device)
            z = z - net(z, t, cond) / k
        return z


# -- objectives that break the contract, one way each ----------------------------------------------------------
class NoNfe(Objective):
    Settings = ToyFlowSettings

    def loss(self, net, x, cond):
        return ToyFlow.loss(self, net, x, cond)

    def sample(self, net, noise, cond):
        return noise


class WrongShape(ToyFlow):
    @torch.no_grad()
    def sample(self, net, noise, cond):
        return super().sample(net, noise, cond)[:, :1]  # one action step instead of the chunk


class VectorLoss(ToyFlow):
    def loss(self, net, x, cond):
        per_sample = (net(x, torch.zeros(x.shape[0]), cond) - x).pow(2).flatten(1).mean(1)
        return per_sample, {}  # (B,), not a scalar


class NanLoss(ToyFlow):
    def loss(self, net, x, cond):
        loss, metrics = super().loss(net, x, cond)
        return loss * float("nan"), metrics


class WrongNfe(ToyFlow):
    @property
    def nfe(self) -> int:
        return 1  # sample makes sample_steps = 2 calls


@dataclasses.dataclass
class NoDefaultSettings:
    sample_steps: int  # no default: the Settings cannot be built from their defaults


class NoDefault(ToyFlow):
    Settings = NoDefaultSettings


class NotAnObjective:
    """Looks like one, is not one."""

    nfe = 1
