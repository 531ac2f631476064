"""What du/dt costs: one training step of OMP-JVP (forward-mode torch.func.jvp), OMP-DDE (central finite
difference) and MP1 (the reference code's double-backward JVP), on ONE network, timed in interleaved rounds.

The three share the network and the optimiser (only the objective differs), and every round reseeds torch before
each step, so all three draw the same (t, r) and move the same samples: the comparison is of the derivative alone.
The step is `omp_bench.run.step.train_step`, the one training uses (via `profiling.training_step`).
"""
from __future__ import annotations

import os

import torch

from omp_bench.bench import interleaved
from omp_bench.bench.profiling import build, sync, synthetic_batch, training_step
from omp_bench.core.config import resolve

# label -> (method, objective overrides)
CONFIGURATIONS = {
    "omp-jvp (forward JVP)": ("omp-jvp", {"jvp_mode": "forward"}),
    "omp-dde": ("omp-dde", {}),
    "mp1 (double-backward JVP)": ("mp1", {"jvp_mode": "mp1"}),
}
REFERENCE = "omp-dde"


def compare_derivative_steps(task: str, profile: str, batch: int, points: int, rounds: int, device: str = "cpu",
                             conv_impl: str = "auto", warmup: int = 1) -> list[interleaved.InterleavedTiming]:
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
    return interleaved.summarise(times, REFERENCE, interleaved.clocks_for(device))
