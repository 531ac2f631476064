"""Auxiliary losses shared by the objectives: adaptive L2, directional alignment, dispersive loss."""
from __future__ import annotations

import torch


def adaptive_l2(err: torch.Tensor, p: float, c: float, reduce: str = "mean") -> torch.Tensor:
    """MeanFlow's adaptively weighted loss: per sample d = ||err||^2 (mean or sum over elements),
    w = 1 / (d + c)^p (no gradient), loss = mean(w * d). MP1: p = 1 - gamma = 0.5, c 1e-3, mean."""
    d = err.flatten(1).pow(2)
    d = d.mean(1) if reduce == "mean" else d.sum(1)
    w = (d.detach() + c).pow(-p)
    return (w * d).mean()


def directional_alignment(u: torch.Tensor, v: torch.Tensor, eps: float = 1e-6, reduce: str = "chunk",
                          eps_on_u: bool = True) -> torch.Tensor:
    """L_DA = mean -log((cos(u, v) + 1) / 2).

    Its gradient with respect to u is tan(angle/2) / ||u|| along the tangent: independent of ||v||, so it does not
    vanish for slow actions (small ||v||), where the MSE gradient does. reduce='chunk' takes the cosine over the
    whole flattened action chunk, 'step' per action step (then the mean).
    """
    if reduce == "chunk":
        u, v = u.flatten(1), v.flatten(1)
    elif reduce != "step":
        raise ValueError(f"unknown da_reduce {reduce!r}; allowed: chunk, step")
    dot = (u * v).sum(-1)
    nu = u.norm(dim=-1) + (eps if eps_on_u else 0.0)
    nv = v.norm(dim=-1) + eps
    cos = dot / (nu * nv)
    return -torch.log(((cos + 1.0) / 2.0).clamp_min(1e-12)).mean()


def dispersive(features: list[torch.Tensor], tau: float = 1.0, norm: str = "max") -> torch.Tensor:
    """Dispersive loss (InfoNCE-L2 form, no positives): per layer log mean_ij exp(-D_ij / tau) over all B x B pairs
    (the diagonal included), summed over layers. norm='max' divides D by its batch max (MP1), 'dim' by the feature
    dimension (the original)."""
    total = features[0].new_zeros(())
    for f in features:
        z = f.flatten(1)
        d = torch.cdist(z, z).pow(2)
        if norm == "max":
            d = d / d.max().clamp_min(1e-12)
        elif norm == "dim":
            d = d / z.shape[1]
        else:
            raise ValueError(f"unknown disp_norm {norm!r}; allowed: max, dim")
        total = total + torch.log(torch.exp(-d / tau).mean())
    return total
