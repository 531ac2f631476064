"""Gradient starvation (paper Sec. 4.2.2, Fig. 2b, App. C.1.2): a 2-D velocity vector optimised directly.

The paper freezes a network and runs gradient descent on its output vector, started with a substantial magnitude
along a fixed axis and misaligned with the target, for 1,000 steps, towards a target of magnitude 1.0 and one of
0.01. With MSE the angular gradient is 2 rho rho* sin(alpha), so the small target barely rotates the vector:
it collapses the magnitude first. We run that, and the same with MSE + directional alignment (the project's
`losses.directional_alignment`, the same optimiser and learning rate), whose tangential gradient tan(alpha/2)/rho does
not depend on rho*.

Starvation ratio (the paper: "the relative rate of magnitude reduction to the rate of angular correction"; it gives
no formula). Over the first `window` steps:
    SR = [(rho_0 - rho_K) / rho_0] / [(alpha_0 - alpha_K) / alpha_0],  K = window,
the fraction of the initial magnitude removed over the fraction of the initial angular error removed. SR >> 1: the
optimiser shrinks the vector before it turns it (starvation); SR <= 1: it turns at least as fast as it shrinks.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from omp_bench.core.errors import UserError
from omp_bench.methods.losses import directional_alignment
from omp_bench.prelim.report import fmt, markdown_table

LOSSES = ("mse", "mse+da")


@dataclass
class StarvationSettings:
    magnitudes: tuple[float, ...] = (1.0, 0.01)  # rho*: the paper's high and low target magnitudes
    directions: int = 5  # target directions (the paper's "random input states" mapped to angles), one path each
    angle_min_deg: float = 30.0  # target angles drawn uniformly in [min, max] from the start axis (+x)
    angle_max_deg: float = 150.0
    init_norm: float = 1.0  # the start vector: init_norm * (1, 0)
    steps: int = 1000  # the paper's 1,000 steps
    optimizer: str = "sgd"  # sgd (the paper's "gradient descent") | adam
    lr: float = 0.005
    lambda_da: float = 1.0  # OMP's default weight of L_DA
    eps_dir: float = 1e-6
    threshold_deg: float = 5.0  # "converged" angular error
    window: int = 100  # K of the starvation ratio
    seed: int = 0

    def validate(self) -> None:
        if self.optimizer not in ("sgd", "adam"):
            raise UserError(f"unknown optimizer {self.optimizer!r}; allowed: adam, sgd")
        for name in ("directions", "steps", "window"):
            if getattr(self, name) < 1:
                raise UserError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.window > self.steps:
            raise UserError(f"window must be at most steps ({self.steps}), got {self.window}")
        if not self.magnitudes or any(m <= 0 for m in self.magnitudes):
            raise UserError(f"magnitudes must be positive numbers, got {list(self.magnitudes)}")
        if self.lr <= 0 or self.init_norm <= 0 or self.threshold_deg <= 0:
            raise UserError("lr, init-norm and threshold must be positive")
        if not 0 < self.angle_min_deg <= self.angle_max_deg < 180:
            raise UserError(f"target angles must satisfy 0 < min <= max < 180 degrees, got "
                            f"{self.angle_min_deg}, {self.angle_max_deg}")


def target_angles(s: StarvationSettings) -> torch.Tensor:
    """The target directions (radians from +x), the same for every magnitude and loss."""
    g = torch.Generator().manual_seed(s.seed)
    lo, hi = math.radians(s.angle_min_deg), math.radians(s.angle_max_deg)
    return torch.rand(s.directions, generator=g, dtype=torch.float64) * (hi - lo) + lo


def optimise(targets: torch.Tensor, loss: str, s: StarvationSettings) -> torch.Tensor:
    """Gradient steps on one vector per target (rows are independent: the loss is a sum over rows).
    Returns the path, (steps + 1, n, 2)."""
    u = torch.zeros_like(targets)
    u[:, 0] = s.init_norm
    u.requires_grad_(True)
    opt = torch.optim.SGD([u], lr=s.lr) if s.optimizer == "sgd" else torch.optim.Adam([u], lr=s.lr)
    path = [u.detach().clone()]
    for _ in range(s.steps):
        total = (u - targets).pow(2).sum()  # the paper's ||u - u*||^2 per vector
        if loss == "mse+da":
            # directional_alignment averages over rows; times n gives each row its own full-weight term
            total = total + s.lambda_da * len(u) * directional_alignment(u, targets, s.eps_dir)
        opt.zero_grad()
        total.backward()
        opt.step()
        path.append(u.detach().clone())
    return torch.stack(path)


def angular_error_deg(path: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    cos = (path * targets).sum(-1) / (path.norm(dim=-1) * targets.norm(dim=-1)).clamp_min(1e-30)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def starvation_ratio(rho: torch.Tensor, alpha: torch.Tensor, window: int) -> list[float]:
    """Per path: relative magnitude reduction over relative angle reduction in the first `window` steps
    (inf when the angle did not decrease at all)."""
    mag = (rho[0] - rho[window]) / rho[0]
    ang = (alpha[0] - alpha[window]) / alpha[0]
    return [m / a if a > 0 else math.inf for m, a in zip(mag.tolist(), ang.tolist())]


def steps_to(alpha: torch.Tensor, threshold_deg: float) -> list[int | None]:
    """Per path: the first step whose angular error is at most the threshold (None: never in the run)."""
    out = []
    for col in alpha.T:
        hit = (col <= threshold_deg).nonzero()
        out.append(int(hit[0]) if len(hit) else None)
    return out


def rebound(alpha: torch.Tensor, hits: list[int | None]) -> float | None:
    """The largest angular error over all paths after each first reached the threshold (None: none did)."""
    after = [alpha[k:, i].max().item() for i, k in enumerate(hits) if k is not None]
    return max(after) if after else None


def _median(values: list) -> float | None:
    """Median over paths; None (never reached) counts as infinite, and an infinite median is returned as None
    for step counts (they are ints or None) and as inf for ratios."""
    vals = sorted(math.inf if v is None else v for v in values)
    n = len(vals)
    m = vals[n // 2] if n % 2 else (vals[n // 2 - 1] + vals[n // 2]) / 2
    if math.isinf(m) and any(v is None for v in values):
        return None
    return m


def run(s: StarvationSettings) -> dict:
    """All paths and their summaries: {'settings', 'angles_deg', 'cases': [{loss, magnitude, path, ...}]}."""
    s.validate()
    angles = target_angles(s)
    unit = torch.stack([angles.cos(), angles.sin()], dim=1)
    cases = []
    for loss in LOSSES:
        for mag in s.magnitudes:
            targets = mag * unit
            path = optimise(targets, loss, s)
            alpha = angular_error_deg(path, targets)
            rho = path.norm(dim=-1)
            sr = starvation_ratio(rho, alpha, s.window)
            hits = steps_to(alpha, s.threshold_deg)
            cases.append({
                "loss": loss, "magnitude": mag, "path": path.tolist(), "angle_deg": alpha.tolist(),
                "targets": targets.tolist(), "starvation_ratio": sr, "steps_to_threshold": hits,
                "median_starvation_ratio": _median(sr), "median_steps_to_threshold": _median(hits),
                "angle_at_window_deg": alpha[s.window].mean().item(),
                "rho_at_window": rho[s.window].mean().item(),
                "final_angle_deg": alpha[-1].mean().item(), "final_rho": rho[-1].mean().item(),
                # the worst angular error after a path first reached the threshold: shows a path that converged
                # and bounced out again (DA's 1/rho gradient under plain gradient descent does, near small targets)
                "rebound_max_angle_deg": rebound(alpha, hits),
            })
    return {"settings": asdict(s), "angles_deg": torch.rad2deg(angles).tolist(), "cases": cases}


# -- report --------------------------------------------------------------------------------------------------------
PAPER = {  # what the paper reports for each case (it gives no numbers for this experiment, only the shape)
    ("mse", "high"): "rapid angular convergence; magnitude and direction corrected together",
    ("mse", "low"): "magnitude collapses first, significant lag in angle; SR 'significantly greater than one'",
    ("mse+da", "high"): "not run in the paper",
    ("mse+da", "low"): "not run; Sec. 4.3.1 claims a non-vanishing directional gradient as the target shrinks",
}


def markdown(result: dict) -> str:
    s = result["settings"]
    high = max(s["magnitudes"])
    rows = []
    for c in result["cases"]:
        srs = c["starvation_ratio"]
        hits = c["steps_to_threshold"]
        rows.append([
            c["loss"].upper().replace("+DA", " + DA"), c["magnitude"], fmt(c["median_starvation_ratio"]),
            f"{fmt(min(srs))}-{fmt(max(srs))}", fmt(c["median_steps_to_threshold"]),
            "-".join(fmt(v) for v in (min(hits, key=_key), max(hits, key=_key))),
            f"{c['angle_at_window_deg']:.1f}", f"{c['rho_at_window']:.3f}",
            f"{c['final_angle_deg']:.2f}", f"{c['final_rho']:.4f}", fmt(c["rebound_max_angle_deg"], 1),
            PAPER[(c["loss"], "high" if c["magnitude"] == high else "low")]])
    head = (f"# Gradient starvation: a 2-D vector optimised directly\n\n"
            f"{s['directions']} target directions in [{s['angle_min_deg']:g}, {s['angle_max_deg']:g}] degrees from "
            f"the start {s['init_norm']:g} * (1, 0); {s['optimizer'].upper()} lr {s['lr']:g}, {s['steps']} steps; "
            f"DA weight {s['lambda_da']:g}. Starvation ratio SR = (relative magnitude reduction) / (relative "
            f"angular-error reduction) over the first {s['window']} steps (median and range over directions); "
            f"'steps to {s['threshold_deg']:g} deg' is the first step at or below that angular error "
            f"('-': not reached in the run).\n\n")
    cols = ["loss", "target rho*", "SR (median)", "SR range", f"steps to {s['threshold_deg']:g} deg (median)",
            "range", f"angle @ {s['window']} (deg)", f"rho @ {s['window']}", "final angle (deg)", "final rho",
            "max angle after reaching it (deg)", "paper"]
    return head + markdown_table(cols, rows) + "\n" + verdict(result) + "\n"


def _key(v):
    return math.inf if v is None else v


def verdict(result: dict) -> str:
    """Plain sentences: where the measurement agrees with the paper's claims and where not."""
    s = result["settings"]
    by = {(c["loss"], c["magnitude"]): c for c in result["cases"]}
    hi, lo = max(s["magnitudes"]), min(s["magnitudes"])
    out = []
    mh, ml = by[("mse", hi)], by[("mse", lo)]
    lag = _ratio(ml["median_steps_to_threshold"], mh["median_steps_to_threshold"])
    sr_lo = ml["median_starvation_ratio"]
    agree = sr_lo is not None and sr_lo > 1 and (mh["median_starvation_ratio"] or 0) < sr_lo
    out.append(f"- MSE: SR {fmt(sr_lo)} for rho* = {lo:g} against {fmt(mh['median_starvation_ratio'])} for "
               f"rho* = {hi:g}; the small target reaches {s['threshold_deg']:g} deg after "
               f"{fmt(ml['median_steps_to_threshold'])} steps against {fmt(mh['median_steps_to_threshold'])}"
               f" ({lag} slower). " + ("Agrees with the paper: the magnitude collapses before the direction turns."
                                        if agree else "Does NOT show the paper's starvation."))
    dh, dl = by[("mse+da", hi)], by[("mse+da", lo)]
    sr_da = dl["median_starvation_ratio"]
    fixed = sr_da is not None and sr_lo is not None and sr_da < sr_lo
    out.append(f"- MSE + DA: SR {fmt(sr_da)} for rho* = {lo:g} and {fmt(dh['median_starvation_ratio'])} for "
               f"rho* = {hi:g}; {s['threshold_deg']:g} deg after {fmt(dl['median_steps_to_threshold'])} and "
               f"{fmt(dh['median_steps_to_threshold'])} steps. "
               + ("DA removes the starvation, as Sec. 4.3.1 claims" if fixed else "DA does NOT remove it")
               + f"; its final magnitude for rho* = {lo:g} is {dl['final_rho']:.4f} (MSE: {ml['final_rho']:.4f})"
               f"; after first reaching {s['threshold_deg']:g} deg its angular error goes back up to "
               f"{fmt(dl['rebound_max_angle_deg'], 1)} deg (MSE: {fmt(ml['rebound_max_angle_deg'], 1)})"
               + (": near a small target a step of this size turns the vector too far (under plain gradient descent DA's "
                     "gradient grows as 1/rho)."
                  if (dl["rebound_max_angle_deg"] or 0) > s["threshold_deg"] else ": it stays converged."))
    return "\n".join(out) + "\n"


def _ratio(a, b) -> str:
    if a is None or b is None or b == 0:
        return "n/a"
    return f"{a / b:.1f}x"


def figure(result: dict):
    """Row per loss: optimisation paths, the same near the origin, angular error against step."""
    from omp_bench.report.plots import COLORS, pyplot

    plt = pyplot()
    s = result["settings"]
    hi = max(s["magnitudes"])
    fig, axes = plt.subplots(len(LOSSES), 3, figsize=(13, 4.2 * len(LOSSES)))
    for row, loss in zip(axes, LOSSES):
        for c in (c for c in result["cases"] if c["loss"] == loss):
            color = COLORS["blue"] if c["magnitude"] == hi else COLORS["orange"]
            path = torch.tensor(c["path"])
            tg = torch.tensor(c["targets"])
            label = f"rho* = {c['magnitude']:g}"
            for i in range(path.shape[1]):
                for ax in row[:2]:
                    ax.plot(path[:, i, 0], path[:, i, 1], color=color, lw=1.2, alpha=0.8,
                            label=label if i == 0 else None)
                    ax.plot(*tg[i].tolist(), marker="x", color=color, ms=7)
                row[2].plot(torch.tensor(c["angle_deg"])[:, i], color=color, lw=1.2, alpha=0.8,
                            label=label if i == 0 else None)
        name = "MSE" if loss == "mse" else f"MSE + DA (lambda {s['lambda_da']:g})"
        row[0].set_title(f"{name}: optimisation paths")
        row[0].plot(s["init_norm"], 0, "ko", ms=5)
        row[0].set_aspect("equal")
        zoom = 3 * min(s["magnitudes"])
        row[1].set_xlim(-zoom, zoom)
        row[1].set_ylim(-zoom, zoom)
        row[1].set_aspect("equal")
        row[1].set_title(f"{name}: near the origin (the rho* = {min(s['magnitudes']):g} targets)")
        row[2].axhline(s["threshold_deg"], color=COLORS["grey"], ls="--", lw=0.8)
        row[2].set_xlabel("step")
        row[2].set_ylabel("angular error (deg)")
        row[2].set_title(f"{name}: angular error")
        for ax in row:
            ax.grid(alpha=0.3)
        row[0].legend(loc="best", fontsize=8)
        row[2].legend(loc="best", fontsize=8)
    fig.suptitle(f"Gradient starvation: {s['optimizer'].upper()} lr {s['lr']:g} on a 2-D vector")
    fig.tight_layout()
    return fig


def write(result: dict, out: Path) -> list[Path]:
    """results files: starvation.md, starvation.json (summaries, no paths), prelim-starvation.png/.pdf."""
    from omp_bench.report.plots import save_figure
    from omp_bench.core.store import atomic_write_json, atomic_write_text

    out = Path(out)
    md = markdown(result)
    atomic_write_text(out / "starvation.md", md)
    light = {**result, "cases": [{k: v for k, v in c.items() if k not in ("path", "angle_deg")}
                                 for c in result["cases"]]}
    atomic_write_json(out / "starvation.json", light)
    return [out / "starvation.md", out / "starvation.json", *save_figure(figure(result), out / "prelim-starvation")]
