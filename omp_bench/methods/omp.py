"""OMP: MeanFlow + directional alignment (+ MP1's dispersive loss), with du/dt by JVP (OMP-JVP) or by the
central finite difference (OMP-DDE). OMP-JVP with lambda_da = 0 is MP1 (the paper's "-L_DA" row equals MP1's).

Ablation switches are settings: lambda_da: 0 (-L_DA), lambda_disp: 0 (-L_dis), epsilon (OMP-DDE).
"""
from __future__ import annotations

from pydantic.dataclasses import dataclass

from omp_bench.core.validation import NonNegative
from omp_bench.methods.meanflow import MeanFlow, MeanFlowSettings


@dataclass
class OMPSettings(MeanFlowSettings):
    # The paper gives no lambda_DA. 1.0 keeps DA's gradient (about tan(angle/2)/||u||) a modest fraction of the
    # adaptive MSE's (about 2/sqrt(D)); docs/methods.md gives the reasoning and the sweep {0.1, 0.5, 1, 2}.
    lambda_da: NonNegative = 1.0


class OMP(MeanFlow):
    Settings = OMPSettings
