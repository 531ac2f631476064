"""Spectral bias (paper Sec. 4.2.1, Fig. 2a, App. C.1.1 and C.2.1): policies trained on a sum of sines.

The paper trains "a Vanilla Multi-step policy, a standard MeanFlow policy, and OMP using identical network
backbones" on a(tau) = sum_i A_i sin(2 pi f_i tau + phi_i), f in {1, 2, 4, 8} Hz, with "the phase randomized for every
training sample" so that the network learns "the function mapping time and phase" to the signal, and reports the
magnitude response |H(f)| = |FFT(a_pred)| / |FFT(a_trajectory)| at each frequency. It does not say what the policy is
conditioned on, so our setup (docs/prelim.md):

- the action chunk is the trajectory: `horizon` samples of tau in [0, 1) s (1-D actions), so f Hz is FFT bin f;
- the observation (condition) is (cos phi_i, sin phi_i) of the four phases, drawn fresh for every sample: the
  trajectory is a deterministic function of the observation, as in a demonstration dataset with one expert;
- the backbone is a small MLP applied at every trajectory sample (the paper's "MLPs mapping time and phase"): its
  input at sample j is the noisy action z_j, an embedding of tau_j, embeddings of the flow times t and r, and the
  condition. Frequency in tau is then something the network has to represent, so its own spectral bias shows;
  `time_embed` chooses how tau, t and r enter (the UNet's sinusoidal embedding + MLP, or the raw scalar + MLP);
- the three objectives are the project's: `MeanFlow` with r = t and plain MSE, integrated in `flow_steps` Euler
  steps (vanilla multi-step flow matching); `MeanFlow` with MP1's settings, one step; `OMP` (MeanFlow + DA), one step.
  The dispersive loss is off for both (it needs a batch of encoder features; the comparison is about DA).
  Same initial weights, optimiser, batches and noise draws for all three.

Besides the paper's |H(f)| (a ratio of magnitudes: blind to the phase) we report the coherent response
Re(mean P(f) / X(f)), which is 1 only when amplitude and phase are both right, and the relative trajectory error.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from omp_bench.core.errors import UserError
from omp_bench.methods.meanflow import MeanFlow, MeanFlowSettings
from omp_bench.model.unet1d import time_mlp
from omp_bench.methods.omp import OMP, OMPSettings
from omp_bench.prelim.report import markdown_table

METHODS = ("flow", "meanflow", "omp")
LABELS = {"flow": "vanilla multi-step (flow matching)", "meanflow": "MeanFlow (1 step)", "omp": "OMP (1 step)"}
# The paper's reported |H(f)| (App. C.2.1): vanilla flat at about 1.0; MeanFlow about 0.28 and OMP about 0.85 at
# 1 Hz, both lower at 2, 4, 8 Hz (values there only in a figure we do not have), OMP above MeanFlow everywhere.
PAPER = {"flow": {1: 1.0, 2: 1.0, 4: 1.0, 8: 1.0}, "meanflow": {1: 0.28}, "omp": {1: 0.85}}


@dataclass
class SpectralSettings:
    freqs: tuple[int, ...] = (1, 2, 4, 8)  # Hz; the chunk spans 1 s, so f is FFT bin f
    amplitude: float = 0.25  # A_i of every sine: the sum stays in [-1, 1], the range of normalised actions
    horizon: int = 32  # samples per trajectory (Nyquist 16 Hz)
    methods: tuple[str, ...] = METHODS
    # training steps at which the policy is measured (one run per method); 2000 keeps the default command under two
    # minutes on a busy 2-core CPU
    budgets: tuple[int, ...] = (200, 1000, 2000)
    batch: int = 32
    lr: float = 1e-3
    hidden: int = 64
    layers: int = 3
    embed_dim: int = 32
    time_embed: str = "sinusoidal"  # sinusoidal (the UNet's SinusoidalPosEmb + MLP) | raw (the scalar + MLP)
    embed_scale: float = 100.0  # sinusoidal only: times are multiplied by this first (DP's 0..100 step range)
    flow_steps: int = 10  # Euler steps of the vanilla multi-step policy
    lambda_da: float = 1.0  # OMP's default
    derivative: str = "dde"  # du/dt of MeanFlow and OMP: dde (OMP-DDE's; 2x cheaper here than jvp) | jvp
    eval_conditions: int = 64
    seed: int = 0

    def validate(self) -> None:
        for name, value, allowed in (("time_embed", self.time_embed, ("sinusoidal", "raw")),
                                     ("derivative", self.derivative, ("jvp", "dde"))):
            if value not in allowed:
                raise UserError(f"unknown {name} {value!r}; allowed: {', '.join(allowed)}")
        for m in self.methods:
            if m not in METHODS:
                raise UserError(f"unknown method {m!r}; allowed: {', '.join(METHODS)}")
        if not self.methods:
            raise UserError(f"no methods given; allowed: {', '.join(METHODS)}")
        if not self.budgets or any(b < 1 for b in self.budgets) or list(self.budgets) != sorted(set(self.budgets)):
            raise UserError(f"budgets must be increasing positive step counts, got {list(self.budgets)}")
        if not self.freqs or any(f < 1 or f >= self.horizon / 2 for f in self.freqs):
            raise UserError(f"frequencies must be whole Hz in [1, horizon/2) = [1, {self.horizon / 2:g}), "
                            f"got {list(self.freqs)}")
        for name in ("batch", "hidden", "layers", "embed_dim", "flow_steps", "eval_conditions"):
            if getattr(self, name) < 1:
                raise UserError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.lr <= 0 or self.amplitude <= 0:
            raise UserError("lr and amplitude must be positive")


# -- data ----------------------------------------------------------------------------------------------------------
def trajectories(phases: torch.Tensor, s: SpectralSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """phases (B, N) -> the chunks (B, horizon, 1) and the conditions (B, 2N) = (cos phi, sin phi)."""
    tau = torch.arange(s.horizon, dtype=torch.float32) / s.horizon
    f = torch.tensor(s.freqs, dtype=torch.float32)
    a = s.amplitude * torch.sin(2 * math.pi * f[None, None, :] * tau[None, :, None] + phases[:, None, :]).sum(-1)
    return a.unsqueeze(-1), torch.cat([phases.cos(), phases.sin()], dim=-1)


def random_phases(n: int, s: SpectralSettings, generator: torch.Generator) -> torch.Tensor:
    return torch.rand(n, len(s.freqs), generator=generator) * (2 * math.pi)


# -- backbone ------------------------------------------------------------------------------------------------------
class TimeEmbed(nn.Module):
    """One time input (B,) -> (B, dim): the UNet's sinusoidal embedding + MLP, or the raw scalar through an MLP."""

    def __init__(self, kind: str, dim: int, scale: float):
        super().__init__()
        self.kind, self.scale = kind, scale
        self.net = time_mlp(dim) if kind == "sinusoidal" else nn.Sequential(
            nn.Linear(1, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x * self.scale) if self.kind == "sinusoidal" else self.net(x[:, None])


class SinesMLP(nn.Module):
    """u(z, r, t | cond) evaluated at every trajectory sample with shared weights, with the objectives' call
    signature net(z, t, cond, r=None, return_features=False); z is (B, horizon, A)."""

    def __init__(self, horizon: int, cond_dim: int, s: SpectralSettings, action_dim: int = 1):
        super().__init__()
        self.register_buffer("tau", torch.arange(horizon, dtype=torch.float32) / horizon)
        self.tau_embed, self.t_embed, self.r_embed = (TimeEmbed(s.time_embed, s.embed_dim, s.embed_scale)
                                                      for _ in range(3))
        # the first layer on [z_j, emb(tau_j), emb(t), emb(r), cond] split by what varies along which axis (the same
        # map as one Linear on the concatenation, without materialising the (B, horizon, inputs) tensor)
        self.inp_z = nn.Linear(action_dim, s.hidden)
        self.inp_tau = nn.Linear(s.embed_dim, s.hidden, bias=False)
        self.inp_batch = nn.Linear(2 * s.embed_dim + cond_dim, s.hidden, bias=False)
        self.hidden = nn.ModuleList(nn.Linear(s.hidden, s.hidden) for _ in range(s.layers - 1))
        self.out = nn.Linear(s.hidden, action_dim)
        self.act = nn.SiLU()  # cheaper than the UNet's Mish on the B x horizon rows; nothing here depends on it

    def forward(self, z, t, cond, r=None, return_features=False):
        b, n, _ = z.shape
        t = t.reshape(-1).expand(b) if t.numel() == 1 else t.reshape(-1)
        r = t if r is None else (r.reshape(-1).expand(b) if r.numel() == 1 else r.reshape(-1))
        per_batch = torch.cat([self.t_embed(t), self.r_embed(r), cond], dim=-1)
        h = self.inp_z(z) + self.inp_tau(self.tau_embed(self.tau))[None] + self.inp_batch(per_batch)[:, None]
        h = self.act(h)
        features = [h]
        for layer in self.hidden:
            h = self.act(layer(h))
            features.append(h)
        out = self.out(h)
        return (out, features[:-1]) if return_features else out


def tie_r(net):
    """The same network with r fixed to t: an instantaneous-velocity model v(z, t) for multi-step flow matching
    (so MeanFlow's k-step sampler becomes Euler integration)."""
    def call(z, t, cond, r=None, return_features=False):
        return net(z, t, cond, r=t, return_features=return_features)
    return call


def objective(method: str, s: SpectralSettings):
    """The project's objectives with this experiment's settings (dispersive off; see the module docstring)."""
    if method == "flow":
        # r = t on every sample: the MeanFlow identity's derivative term vanishes and the target is v = e - x
        return MeanFlow(MeanFlowSettings(flow_ratio=1.0, guidance_w=1.0, adaptive_p=0.0, lambda_disp=0.0,
                                         lambda_da=0.0, sample_steps=s.flow_steps))
    if method == "meanflow":
        return MeanFlow(MeanFlowSettings(lambda_disp=0.0, lambda_da=0.0, sample_steps=1, derivative=s.derivative))
    return OMP(OMPSettings(lambda_disp=0.0, lambda_da=s.lambda_da, sample_steps=1, derivative=s.derivative))


# -- measurement ---------------------------------------------------------------------------------------------------
def response(pred: torch.Tensor, target: torch.Tensor, freqs) -> dict:
    """Per frequency: |H| = mean |P(f)| / |X(f)| (the paper's), coherent = Re mean P(f) / X(f); and the relative
    trajectory error mean ||p - x|| / ||x||. pred, target: (N, horizon, 1)."""
    p = torch.fft.rfft(pred[..., 0].double(), dim=1)
    x = torch.fft.rfft(target[..., 0].double(), dim=1)
    out = {"H": {}, "coherent": {}}
    for f in freqs:
        ratio = p[:, f] / x[:, f]
        out["H"][f] = ratio.abs().mean().item()
        out["coherent"][f] = ratio.real.mean().item()
    err = (pred - target).flatten(1).norm(dim=1) / target.flatten(1).norm(dim=1)
    out["rel_error"] = err.mean().item()
    return out


def train_method(method: str, s: SpectralSettings, eval_set: dict, progress=None) -> dict:
    """One training run, measured at every budget: {'budgets': {step: response + example}, 'seconds'}."""
    torch.manual_seed(s.seed)  # identical initial weights and noise draws for every method
    net = SinesMLP(s.horizon, 2 * len(s.freqs), s)
    call = tie_r(net) if method == "flow" else net
    obj = objective(method, s)
    opt = torch.optim.Adam(net.parameters(), lr=s.lr)
    data = torch.Generator().manual_seed(s.seed + 1)

    def step() -> float:
        x, cond = trajectories(random_phases(s.batch, s, data), s)
        loss, _ = obj.loss(call, x, cond)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    def measure() -> dict:
        pred = obj.sample(call, eval_set["noise"], eval_set["cond"])
        return {**response(pred, eval_set["x"], s.freqs), "example": pred[0, :, 0].tolist()}

    return train_to_budgets(method, s.budgets, step, measure, progress)


def train_to_budgets(method: str, budgets, step, measure, progress=None) -> dict:
    """Run `step` (one optimiser step, returning its loss) up to the last budget and `measure` the model at each
    budget, with the mean loss of the last 50 steps and the seconds so far: {'budgets': {step: ...}, 'seconds'}.
    Both variants of the experiment (here and prelim/spectral_flowtime.py) train through it."""
    results, losses = {}, []
    start = time.perf_counter()
    for n in range(1, budgets[-1] + 1):
        losses.append(step())
        if n in budgets:
            r = measure()
            r["loss"] = sum(losses[-50:]) / len(losses[-50:])
            r["seconds"] = time.perf_counter() - start
            results[n] = r
            if progress:
                progress(method, n, r)
    return {"budgets": results, "seconds": time.perf_counter() - start}


def run(s: SpectralSettings, progress=None) -> dict:
    s.validate()
    g = torch.Generator().manual_seed(s.seed + 2)
    x, cond = trajectories(random_phases(s.eval_conditions, s, g), s)
    eval_set = {"x": x, "cond": cond, "noise": torch.randn(x.shape, generator=g)}
    tau = (torch.arange(s.horizon) / s.horizon).tolist()
    return {"settings": asdict(s), "tau": tau, "example_target": x[0, :, 0].tolist(),
            "methods": {m: train_method(m, s, eval_set, progress) for m in s.methods}}


# -- report --------------------------------------------------------------------------------------------------------
def markdown(result: dict) -> str:
    s = result["settings"]
    freqs = s["freqs"]
    head = (f"# Magnitude response |H(f)| on a sum of sines ({', '.join(f'{f:g}' for f in freqs)} Hz)\n\n"
            f"Chunk of {s['horizon']} samples over 1 s, amplitude {s['amplitude']:g} per sine, condition = "
            f"(cos, sin) of the random phases; per-sample MLP ({s['layers']} x {s['hidden']}, time embedding "
            f"'{s['time_embed']}'), Adam lr {s['lr']:g}, batch {s['batch']}; vanilla integrates "
            f"{s['flow_steps']} Euler steps; MeanFlow/OMP du/dt by {s['derivative']}, OMP lambda_DA "
            f"{s['lambda_da']:g}; {s['eval_conditions']} held-out conditions with fixed noise. "
            f"|H| = mean |P(f)|/|X(f)| (the paper's); coherent = Re mean P(f)/X(f) (1 only with the right phase "
            f"too). Paper: App. C.2.1.\n\n")
    cols = ["method", "steps"] + [f"|H| {f:g} Hz" for f in freqs] + [f"coh {f:g} Hz" for f in freqs] + \
        ["rel. error", "train s", "paper |H|"]
    rows = []
    for m, res in result["methods"].items():
        for step, r in res["budgets"].items():
            paper = ", ".join(f"{f:g} Hz {v:.2f}" for f, v in PAPER[m].items()) + \
                (" (lower above 1 Hz)" if m != "flow" else "")
            rows.append([LABELS[m], step] + [f"{r['H'][f]:.2f}" for f in freqs] +
                        [f"{r['coherent'][f]:.2f}" for f in freqs] +
                        [f"{r['rel_error']:.2f}", f"{r['seconds']:.0f}", paper])
    return head + markdown_table(cols, rows) + "\n" + verdict(result) + "\n"


def verdict(result: dict) -> str:
    """Plain sentences at the largest budget: where the measurement agrees with the paper and where not."""
    s = result["settings"]
    freqs = s["freqs"]
    last = {m: res["budgets"][max(res["budgets"])] for m, res in result["methods"].items()}
    budget = max(s["budgets"])
    out = [f"At {budget} steps:"]
    if "flow" in last:
        h = [last["flow"]["H"][f] for f in freqs]
        flat = all(0.85 <= v <= 1.15 for v in h)
        out.append(f"- vanilla: |H| {', '.join(f'{v:.2f}' for v in h)} -- "
                   + ("flat near 1.0: agrees with the paper." if flat else
                      "NOT flat near 1.0 as the paper reports (within 0.85-1.15 is our reading of 'about 1.0')."))
    for m in ("meanflow", "omp"):
        if m not in last:
            continue
        h = [last[m]["H"][f] for f in freqs]
        paper = PAPER[m][1]
        close = abs(h[0] - paper) <= 0.1
        lowpass = h[-1] < 0.9 * h[0]  # the highest frequency at least 10 % below the lowest
        out.append(f"- {LABELS[m]}: |H(1 Hz)| {h[0]:.2f} against the paper's {paper:.2f} ("
                   + ("close" if close else "higher" if h[0] > paper else "lower") + f"); |H| over frequency "
                   f"{', '.join(f'{v:.2f}' for v in h)}: "
                   + ("the highest frequency 10 % or more below the lowest (low-pass), as the paper says." if lowpass
                      else "NOT low-pass (the paper says it is)."))
    if "flow" in last and len(last) > 1:
        # the paper's point is not low-pass as such but low-pass *where the multi-step policy is not*: compare the
        # highest frequency's response relative to the lowest's
        rel = {m: last[m]["H"][freqs[-1]] / max(last[m]["H"][freqs[0]], 1e-12) for m in last}
        one_step = [m for m in last if m != "flow"]
        more = [m for m in one_step if rel[m] < rel["flow"] - 0.05]
        out.append(f"- |H({freqs[-1]:g} Hz)| / |H({freqs[0]:g} Hz)|: " + ", ".join(f"{m} {rel[m]:.2f}" for m in last)
                   + ". " + ("One-step training attenuates the high frequency more than the multi-step policy ("
                             + ", ".join(more) + "), as the paper says." if more else
                             "No one-step policy attenuates the high frequency more than the multi-step one: "
                             "whatever low-pass there is comes from the network, not the one-step objective "
                             "(the paper says the objective causes it)."))
    if "meanflow" in last and "omp" in last:
        # the paper's claim is "OMP increases the magnitude response"; above 1.0 a larger |H| is an overshoot,
        # so we also say which one is closer to 1
        h_o, h_m = last["omp"]["H"], last["meanflow"]["H"]
        above = sum(h_o[f] > h_m[f] for f in freqs)
        closer = sum(abs(h_o[f] - 1) < abs(h_m[f] - 1) for f in freqs)
        out.append(f"- OMP's |H| above MeanFlow's at {above} of {len(freqs)} frequencies (the paper: at all of them)"
                   f"; closer to 1.0 at {closer} of {len(freqs)}.")
    return "\n".join(out) + "\n"


def figure(result: dict):
    """(a) target and generated trajectories at the largest budget, one held-out condition; then one panel per budget:
    |H(f)| per method (solid; stars: the paper's values, on the last panel) and the coherent response (dashed)."""
    from omp_bench.report.plots import COLORS, pyplot

    plt = pyplot()
    s = result["settings"]
    colors = {"flow": COLORS["blue"], "meanflow": COLORS["orange"], "omp": COLORS["green"]}
    budgets = list(s["budgets"])
    fig, axes = plt.subplots(1, 1 + len(budgets), figsize=(5.2 * (1 + len(budgets)), 4.2), squeeze=False)
    axes = axes[0]
    tau = result["tau"]
    axes[0].plot(tau, result["example_target"], color="k", lw=2.2, label="target")
    for m, res in result["methods"].items():
        axes[0].plot(tau, res["budgets"][budgets[-1]]["example"], color=colors[m], lw=1.3, label=LABELS[m])
        for ax, step in zip(axes[1:], budgets):
            r = res["budgets"][step]
            ax.plot(s["freqs"], [r["H"][f] for f in s["freqs"]], marker="o", color=colors[m], label=f"{m} |H|")
            ax.plot(s["freqs"], [r["coherent"][f] for f in s["freqs"]], marker="o", mfc="none", ls="--",
                    color=colors[m], alpha=0.7, label=f"{m} coherent")
        for f, v in PAPER[m].items():
            axes[-1].plot(f, v, marker="*", ms=15, color=colors[m], markeredgecolor="k", ls="none")
    axes[0].set_title(f"(a) one held-out condition, {budgets[-1]} steps")
    axes[0].set_xlabel("tau (s)")
    top = max(1.3, max(max(r["H"].values()) for res in result["methods"].values() for r in res["budgets"].values()))
    for ax, step in zip(axes[1:], budgets):
        ax.set_title(f"|H(f)| after {step} steps" + (" (stars: paper)" if step == budgets[-1] else ""))
        ax.set_xscale("log", base=2)
        ax.set_xticks(s["freqs"], [f"{f:g}" for f in s["freqs"]])
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylim(min(-0.1, ax.get_ylim()[0]), top + 0.05)
        ax.axhline(1.0, color=COLORS["grey"], lw=0.8, ls=":")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    axes[1].legend(fontsize=7, loc="best")
    fig.suptitle(f"Sum of sines: magnitude response (solid) and coherent response (dashed), time embedding "
                 f"'{s['time_embed']}'")
    fig.tight_layout()
    return fig


def load(path: Path) -> dict:
    """A result back from its JSON (whose keys became strings), to redraw its table or figure without training."""
    import json

    result = json.loads(Path(path).read_text())
    for res in result["methods"].values():
        res["budgets"] = {int(step): {**r, "H": {int(f): v for f, v in r["H"].items()},
                                      "coherent": {int(f): v for f, v in r["coherent"].items()}}
                          for step, r in res["budgets"].items()}
    return result


def write(result: dict, out: Path, name: str = "spectral", render=None) -> list[Path]:
    """out/<name>.md, out/<name>.json (everything), out/prelim-<name>.png/.pdf; `render` = (markdown, figure) of
    another variant (spectral_flowtime's), this module's by default."""
    from omp_bench.report.plots import save_figure
    from omp_bench.core.store import atomic_write_json, atomic_write_text

    to_markdown, to_figure = render or (markdown, figure)
    out = Path(out)
    atomic_write_text(out / f"{name}.md", to_markdown(result))
    atomic_write_json(out / f"{name}.json", result)
    return [out / f"{name}.md", out / f"{name}.json", *save_figure(to_figure(result), out / f"prelim-{name}")]
