"""MP1 (Sheng et al. 2025): MeanFlow with the dispersive loss and no directional alignment.

Its recipe is MeanFlowSettings' defaults, every quirk a named setting: flow_ratio 0.5, logit-normal(-0.4, 1),
guidance_w 2.0 (v_hat), adaptive gamma 0.5 / c 1e-3 (mean), dispersive on the first two down stages (max-normalised,
tau 1, weight 0.5). jvp_mode: forward (torch.func.jvp) by default; 'mp1' is the reference code's
torch.autograd.functional.jvp(create_graph=True), kept so its cost can be measured. OMP-JVP with lambda_da 0 is
this objective (the paper's "-L_DA" row equals MP1's), so both share omp_bench.meanflow.MeanFlow.
"""
from __future__ import annotations

from pydantic.dataclasses import dataclass

from omp_bench.core.validation import NonNegative
from omp_bench.methods.meanflow import MeanFlow, MeanFlowSettings


@dataclass
class MP1Settings(MeanFlowSettings):
    lambda_da: NonNegative = 0.0  # MP1 has no directional alignment; pinned here, whatever MeanFlow's default becomes


class MP1(MeanFlow):
    Settings = MP1Settings
