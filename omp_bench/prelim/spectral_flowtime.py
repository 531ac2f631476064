"""Spectral bias, the paper's own setting (App. C.1.1, Fig. 2a): the sines live in the *flow* time.

App. C.1.1 builds a velocity field v(t) = sum_i A sin(2 pi f_i t + phi_i) over the flow time t in [0, 1], the phases
random for every sample, and trains two identical MLPs on it: flow matching regresses v(t), MeanFlow regresses the
average velocity u(r, t) = 1/(t - r) int_r^t v, "computed analytically in the data loader". Both are then compared in
velocity space through the "inverse transform": MeanFlow's implied instantaneous velocity is
v_hat = u_hat + (t - r) d u_hat / dt (the MeanFlow identity, the derivative by autograd).

This is a regression of a known function, not a policy: there is no noise, no sampler and no action time, which is
why it can show the 1/omega low-pass that the policy experiment (prelim/spectral.py) does not (docs/prelim.md).
Measured, beside the paper's "about 1/64" at 8 Hz against 1 Hz:
- the power of each frequency in the regression targets, relative to its power in v: at r = 0, u(0, t) = (x(t) -
  x(0)) / t, so a sine's amplitude falls as 1 / (omega t) and 8 Hz carries 1/64 of 1 Hz's power; over the (r, t)
  pairs the training draws, the ratio is what the network is actually shown;
- each model's |H(f)| and coherent response of its velocity on a grid of t with r = 0 (spectral.response), and
  the relative velocity error.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from omp_bench.core.errors import UserError
from omp_bench.prelim.report import markdown_table
from omp_bench.prelim.spectral import TimeEmbed, response, train_to_budgets

METHODS = ("flow", "meanflow")
LABELS = {"flow": "flow matching (regresses v)", "meanflow": "MeanFlow (regresses u, inverse transform)"}
PAPER_RATIO = 1 / 64  # App. C.1.1 / Sec. 4.2.1: the 8 Hz signal attenuated by about 1/64 relative to 1 Hz


@dataclass
class FlowTimeSettings:
    freqs: tuple[int, ...] = (1, 2, 4, 8)  # Hz over the flow time's unit interval: f is FFT bin f of the grid
    amplitude: float = 0.25
    grid: int = 64  # evaluation samples of t in [0, 1) (Nyquist 32 Hz)
    methods: tuple[str, ...] = METHODS
    budgets: tuple[int, ...] = (200, 1000, 2000)
    batch: int = 256  # (phase, r, t) samples per step
    lr: float = 1e-3
    hidden: int = 128
    layers: int = 3
    embed_dim: int = 32
    time_embed: str = "sinusoidal"
    embed_scale: float = 100.0
    eval_conditions: int = 64
    target_samples: int = 100_000  # Monte Carlo (r, t) pairs for the target power ratio
    seed: int = 0

    def validate(self) -> None:
        if self.time_embed not in ("sinusoidal", "raw"):
            raise UserError(f"unknown time_embed {self.time_embed!r}; allowed: sinusoidal, raw")
        for m in self.methods:
            if m not in METHODS:
                raise UserError(f"method {m!r} is not in the flow-time variant; allowed: {', '.join(METHODS)}")
        if not self.methods:
            raise UserError(f"no methods given; allowed: {', '.join(METHODS)}")
        if not self.budgets or any(b < 1 for b in self.budgets) or list(self.budgets) != sorted(set(self.budgets)):
            raise UserError(f"budgets must be increasing positive step counts, got {list(self.budgets)}")
        if max(self.freqs) * 2 >= self.grid:
            raise UserError(f"grid {self.grid} must exceed twice the highest frequency {max(self.freqs)}")


# -- data: the sines over flow time and their exact running averages ------------------------------------------------
def velocity(t: torch.Tensor, phases: torch.Tensor, s: FlowTimeSettings) -> torch.Tensor:
    """v(t) for (B,) times and (B, N) phases -> (B,)."""
    w = 2 * math.pi * torch.tensor(s.freqs, dtype=t.dtype)
    return s.amplitude * torch.sin(w * t[:, None] + phases).sum(-1)


def average_velocity(r: torch.Tensor, t: torch.Tensor, phases: torch.Tensor, s: FlowTimeSettings) -> torch.Tensor:
    """u(r, t) = 1/(t - r) int_r^t v, exactly (B,); v(t) where t = r."""
    w = 2 * math.pi * torch.tensor(s.freqs, dtype=t.dtype)
    d = (t - r)[:, None]
    integral = (torch.cos(w * r[:, None] + phases) - torch.cos(w * t[:, None] + phases)) / w
    safe = torch.where(d.abs() > 1e-6, d, torch.ones_like(d))
    per_freq = torch.where(d.abs() > 1e-6, integral / safe, torch.sin(w * t[:, None] + phases))
    return s.amplitude * per_freq.sum(-1)


def draw(n: int, s: FlowTimeSettings, g: torch.Generator):
    """Phases (n, N) and a sorted pair r <= t of uniform flow times, as MeanFlow draws (t, r)."""
    phases = torch.rand(n, len(s.freqs), generator=g) * (2 * math.pi)
    a, b = torch.rand(n, generator=g), torch.rand(n, generator=g)
    return phases, torch.minimum(a, b), torch.maximum(a, b)


def target_power_ratio(s: FlowTimeSettings, fine_grid: int = 4096) -> dict:
    """Power of each sine in the MeanFlow target relative to its power in v, three ways:
    - envelope: over an interval of length d a sine's share of u(r, t) is sinc(omega d / 2), at most 2 / (omega d);
      the bound's power falls as 1 / omega^2, so 8 Hz against 1 Hz is (1/8)^2 = 1/64 (the paper's Theorem);
    - spectrum: u(0, t) = (x(t) - x(0)) / t as a signal over the flow time, its FFT bin f against v's (a fine
      midpoint grid, since u's 1/t weight is steep near t = 0), averaged over phases;
    - drawn: the mean of sinc^2 over the (r, t) pairs training draws: what the network is shown."""
    g = torch.Generator().manual_seed(s.seed + 3)
    _, r, t = draw(s.target_samples, s, g)
    grid = (torch.arange(fine_grid, dtype=torch.float64) + 0.5) / fine_grid
    phases = torch.linspace(0, 2 * math.pi, 17, dtype=torch.float64)[:-1, None]
    out = {"envelope": {}, "spectrum": {}, "drawn": {}}
    for f in s.freqs:
        w = 2 * math.pi * f
        half = w * (t - r).double() / 2
        out["drawn"][f] = torch.where(half > 0, torch.sin(half) / half, torch.ones_like(half)).pow(2).mean().item()
        v = torch.sin(w * grid + phases)
        u = (torch.cos(phases) - torch.cos(w * grid + phases)) / (w * grid)
        spectrum = torch.fft.rfft(u, dim=1)[:, f].abs().pow(2) / torch.fft.rfft(v, dim=1)[:, f].abs().pow(2)
        out["spectrum"][f] = spectrum.mean().item()
        out["envelope"][f] = (min(s.freqs) / f) ** 2  # relative to the lowest frequency's bound
    return out


# -- the two regressions -----------------------------------------------------------------------------------------------
class TimeMLP(nn.Module):
    """[emb(t), emb(r), cos phi, sin phi] -> a scalar velocity (flow matching never looks at r)."""

    def __init__(self, s: FlowTimeSettings):
        super().__init__()
        self.t_embed, self.r_embed = (TimeEmbed(s.time_embed, s.embed_dim, s.embed_scale) for _ in range(2))
        dims = [2 * s.embed_dim + 2 * len(s.freqs)] + [s.hidden] * s.layers
        layers = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.SiLU()]
        self.net = nn.Sequential(*layers, nn.Linear(dims[-1], 1))

    def forward(self, r, t, phases):
        cond = torch.cat([phases.cos(), phases.sin()], dim=-1)
        return self.net(torch.cat([self.t_embed(t), self.r_embed(r), cond], dim=-1))[:, 0]


def implied_velocity(method: str, net: TimeMLP, t: torch.Tensor, phases: torch.Tensor) -> torch.Tensor:
    """The model's instantaneous velocity at (r = 0, t): v_hat itself, or MeanFlow's inverse transform
    u_hat + (t - r) du_hat/dt with the derivative by autograd."""
    r = torch.zeros_like(t)
    if method == "flow":
        with torch.no_grad():
            return net(t, t, phases)
    t = t.detach().requires_grad_(True)
    u = net(r, t, phases)
    (du_dt,) = torch.autograd.grad(u.sum(), t)
    return (u + (t - r) * du_dt).detach()


def train_method(method: str, s: FlowTimeSettings, eval_set: dict, progress=None) -> dict:
    torch.manual_seed(s.seed)  # the same initial weights for both
    net = TimeMLP(s)
    opt = torch.optim.Adam(net.parameters(), lr=s.lr)
    g = torch.Generator().manual_seed(s.seed + 1)  # the same phases and times for both

    def step() -> float:
        phases, r, t = draw(s.batch, s, g)
        if method == "flow":
            loss = (net(t, t, phases) - velocity(t, phases, s)).pow(2).mean()
        else:
            loss = (net(r, t, phases) - average_velocity(r, t, phases, s)).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    def measure() -> dict:
        pred = implied_velocity(method, net, eval_set["t"], eval_set["phases"]).reshape(eval_set["v"].shape)
        return {**response(pred, eval_set["v"], s.freqs), "example": pred[0, :, 0].tolist()}

    return train_to_budgets(method, s.budgets, step, measure, progress)


def run(s: FlowTimeSettings, progress=None) -> dict:
    s.validate()
    g = torch.Generator().manual_seed(s.seed + 2)
    phases = torch.rand(s.eval_conditions, len(s.freqs), generator=g) * (2 * math.pi)
    grid = torch.arange(s.grid, dtype=torch.float32) / s.grid
    t = grid.repeat(s.eval_conditions)
    rep = phases.repeat_interleave(s.grid, dim=0)
    v = velocity(t, rep, s).reshape(s.eval_conditions, s.grid, 1)
    eval_set = {"t": t, "phases": rep, "v": v}
    return {"settings": asdict(s), "variant": "flow-time", "t": grid.tolist(), "example_target": v[0, :, 0].tolist(),
            "target_power": target_power_ratio(s),
            "methods": {m: train_method(m, s, eval_set, progress) for m in s.methods}}


# -- report --------------------------------------------------------------------------------------------------------
def markdown(result: dict) -> str:
    s = result["settings"]
    freqs, lo, hi = s["freqs"], min(s["freqs"]), max(s["freqs"])
    power = result["target_power"]
    head = (f"# Spectral bias in the flow time (App. C.1.1, Fig. 2a): sines of {', '.join(map(str, freqs))} Hz\n\n"
            f"v(t) = sum of sines over the flow time, amplitude {s['amplitude']:g} each, random phases per sample; "
            f"two identical MLPs ({s['layers']} x {s['hidden']}, time embedding '{s['time_embed']}'), Adam lr "
            f"{s['lr']:g}, batch {s['batch']} (r <= t uniform pairs); flow matching regresses v(t), MeanFlow the "
            f"exact u(r, t); both measured in velocity space at r = 0 on {s['grid']} grid times (MeanFlow through "
            f"u + t du/dt, autograd) over {s['eval_conditions']} held-out phase sets.\n\n"
            "Power of each frequency in the regression target, relative to its power in v:\n\n")
    names = {"envelope": "the 2 / (omega d) bound, relative to the lowest frequency's",
             "spectrum": "u(0, t) over the flow time: FFT power at f",
             "drawn": "u(r, t) over the pairs training draws"}
    rows = [[label] + [f"{power[key][f]:.4f}" for f in freqs] + [ratio_cell(power[key][hi] / power[key][lo])]
            for key, label in names.items()]
    rows.append(["the paper (Sec. 4.2.1)"] + ["" for _ in freqs] + [ratio_cell(PAPER_RATIO)])
    table = markdown_table(["target"] + [f"{f} Hz" for f in freqs] + [f"{hi} Hz / {lo} Hz"], rows)
    cols = ["model", "steps"] + [f"|H| {f} Hz" for f in freqs] + [f"coh {f} Hz" for f in freqs] + \
        ["rel. velocity error", "train s"]
    model_rows = []
    for m, res in result["methods"].items():
        for step, r in res["budgets"].items():
            model_rows.append([LABELS[m], step] + [f"{r['H'][f]:.2f}" for f in freqs] +
                              [f"{r['coherent'][f]:.2f}" for f in freqs] +
                              [f"{r['rel_error']:.3f}", f"{r['seconds']:.0f}"])
    return (head + table + "\nRecovered velocity, |H| = mean |P(f)|/|X(f)|, coherent = Re mean P(f)/X(f):\n\n"
            + markdown_table(cols, model_rows) + "\n" + verdict(result) + "\n")


def ratio_cell(ratio: float) -> str:
    return f"{ratio:.4f} (1/{1 / ratio:.0f})"


def verdict(result: dict) -> str:
    s = result["settings"]
    lo, hi = min(s["freqs"]), max(s["freqs"])
    p = {key: by_freq[hi] / by_freq[lo] for key, by_freq in result["target_power"].items()}
    out = [f"- In the flow time the attenuation is in MeanFlow's target itself: {hi} Hz against {lo} Hz, its "
           f"1/omega bound gives 1/{1 / p['envelope']:.0f} of the power (the paper's 1/64 is this bound), the "
           f"spectrum of u(0, t) 1/{1 / p['spectrum']:.0f}, and the (r, t) pairs training draws "
           f"1/{1 / p['drawn']:.0f}."]
    last = {m: res["budgets"][max(res["budgets"])] for m, res in result["methods"].items()}
    if "flow" in last and "meanflow" in last:
        e_f, e_m = last["flow"]["rel_error"], last["meanflow"]["rel_error"]
        h_f, h_m = last["flow"]["H"][hi], last["meanflow"]["H"][hi]
        out.append(f"- At {max(s['budgets'])} steps, {hi} Hz: |H| {h_f:.2f} (flow matching) against {h_m:.2f} "
                   f"(MeanFlow); relative velocity error {e_f:.3f} against {e_m:.3f}: MeanFlow's recovered velocity is "
                   + ("worse, as the paper's Fig. 2a shows." if e_m > e_f else "NOT worse (the paper's Fig. 2a: it is)."))
    return "\n".join(out) + "\n"


def figure(result: dict):
    """(a) one held-out target and the two recovered velocities; (b) |H(f)| per model at each budget."""
    from omp_bench.report.plots import COLORS, pyplot

    plt = pyplot()
    s = result["settings"]
    colors = {"flow": COLORS["blue"], "meanflow": COLORS["orange"]}
    budgets = list(s["budgets"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    axes[0].plot(result["t"], result["example_target"], color="k", lw=2.2, label="v(t)")
    for m, res in result["methods"].items():
        axes[0].plot(result["t"], res["budgets"][budgets[-1]]["example"], color=colors[m], lw=1.3, label=LABELS[m])
        for i, step in enumerate(budgets):
            r = res["budgets"][step]
            axes[1].plot(s["freqs"], [r["H"][f] for f in s["freqs"]], marker="o", color=colors[m],
                         alpha=0.35 + 0.65 * (i + 1) / len(budgets), label=f"{m}, {step} steps")
    axes[0].set_title(f"(a) recovered velocity at r = 0, {budgets[-1]} steps")
    axes[0].set_xlabel("flow time t")
    axes[1].set_title("(b) |H(f)| of the recovered velocity")
    axes[1].set_xscale("log", base=2)
    axes[1].set_xticks(s["freqs"], [str(f) for f in s["freqs"]])
    axes[1].set_xlabel("frequency (Hz)")
    axes[1].axhline(1.0, color=COLORS["grey"], lw=0.8, ls=":")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def write(result: dict, out, name: str = "spectral-flow-time") -> list:
    from omp_bench.prelim import spectral

    return spectral.write(result, out, name, render=(markdown, figure))
