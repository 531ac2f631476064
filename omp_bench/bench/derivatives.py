"""What du/dt costs: one training step of OMP-JVP (one forward-mode pass; and the two-pass no-grad JVP + forward),
OMP-DDE (central finite difference) and MP1 (the reference code's double-backward JVP), on ONE network, timed in
interleaved rounds.

All share the network and the optimiser (only the objective differs), and every round reseeds torch before
each step, so all draw the same (t, r) and move the same samples: the comparison is of the derivative alone.
The step is `omp_bench.run.step.train_step`, the one training uses (via `profiling.training_step`).
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass

import torch

from omp_bench.bench import interleaved
from omp_bench.bench.profiling import build, sync, synthetic_batch, training_step
from omp_bench.bench.profiling import markdown as profiling_markdown
from omp_bench.core.config import resolve

# label -> (method, objective overrides)
JVP, DDE, MP1 = "omp-jvp (forward JVP)", "omp-dde", "mp1 (double-backward JVP)"
CONFIGURATIONS = {
    JVP: ("omp-jvp", {"jvp_mode": "forward"}),
    "omp-jvp (no-grad JVP + forward)": ("omp-jvp", {"jvp_mode": "forward-nograd"}),
    DDE: ("omp-dde", {}),
    MP1: ("mp1", {"jvp_mode": "mp1"}),
}
REFERENCE = DDE
# issue 16's targets: (configuration, reference, largest paired ratio)
GOALS = [(JVP, DDE, 1.15), (JVP, MP1, 0.90)]


@dataclass
class RatioGoal:
    name: str
    reference: str
    clock: str
    ratio: float  # median over rounds of the paired ratio
    low: float  # its 95% bootstrap interval
    high: float
    at_most: float

    @property
    def met(self) -> bool:
        return self.ratio <= self.at_most


def compare_derivative_steps(task: str, profile: str, batch: int, points: int, rounds: int, device: str = "cpu",
                             conv_impl: str = "auto", warmup: int = 1
                             ) -> tuple[list[interleaved.InterleavedTiming], list[RatioGoal]]:
    """Every configuration's step time (with its paired ratio to OMP-DDE) and the goals' paired ratios."""
    from omp_bench.methods import registry as methods

    torch.set_num_threads(int(os.environ.get("OMP_BENCH_THREADS", "1")))
    cfg = resolve("omp-jvp", task, 0, profile, {"network": {"conv_impl": conv_impl}})
    policy = build(cfg, device)
    b = synthetic_batch(cfg, batch, points, device)
    step = training_step(cfg, policy, b)  # the one training step, with training's optimiser, schedule and EMA
    objectives = {}
    for label, (method, over) in CONFIGURATIONS.items():
        spec = methods.get(method)
        objectives[label] = spec.build(spec.objective_settings(over))

    def step_with(label):
        def call():
            policy.objective = objectives[label]
            step()
        return call

    times = interleaved.time_interleaved({label: step_with(label) for label in CONFIGURATIONS}, rounds, warmup,
                                         before=lambda name, r: torch.manual_seed(r),
                                         sync=lambda: sync(device))
    clocks = interleaved.clocks_for(device)
    goals = [RatioGoal(name, ref, clock, *interleaved.paired_ratio(times[clock], name, ref), at_most=limit)
             for clock in clocks for name, ref, limit in GOALS]
    return interleaved.summarise(times, REFERENCE, clocks), goals


def markdown(head: dict, rows: list[interleaved.InterleavedTiming], goals: list[RatioGoal]) -> str:
    """The timing table, then one line per goal: its paired ratio with the interval, and whether it is met."""
    table = profiling_markdown(head, [asdict(r) for r in rows], interleaved.COLUMNS)
    lines = ["", "Goals (issue 16; set for the paper network on CPU):", "",
             "| goal | clock | paired ratio | 95% interval | at most | met |", "|---|---|---|---|---|---|"]
    lines += [f"| {g.name} / {g.reference} | {g.clock} | {g.ratio:.2f} | [{g.low:.2f}, {g.high:.2f}] | "
              f"{g.at_most:.2f} | {'yes' if g.met else 'no'} |" for g in goals]
    return table + "\n".join(lines) + "\n"
