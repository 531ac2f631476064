"""How much of OMP-DDE's du/dt is rounding: its central difference against a float64 forward-mode reference, under
the step's precision (IEEE float32, TF32 convolutions, bf16 autocast) and `objective.dde_precision`.

The difference of two outputs 2 eps apart keeps the digits they do not share: an output error delta becomes a du/dt
error of about delta / eps. TF32 keeps 10 mantissa bits (delta ~ 1e-3 relative), bf16 7, IEEE float32 23.

On CUDA the step's TF32 is cuDNN's own and bf16 autocast the GPU's. Elsewhere `emulated_cuda` stands in for TF32:
while the torch flag asks for TF32 (`torch.backends.cudnn.conv.fp32_precision`, and `torch.backends.cuda.matmul`'s
for matmuls), every float32 convolution (matmul) rounds its two operands to TF32's 10-bit mantissa and accumulates
in float32, as the tensor cores do; so `objective.dde_precision: fp32`, which sets the flags to IEEE around its
passes, is seen switching TF32 off. CPU bf16 autocast is real; the stand-in runs its GroupNorm in float32, as CUDA's
autocast does.

`dudt_error` is the one call: tests/methods/test_dde_precision.py bounds it on the paper network's architecture,
`omp-bench bench dde-precision` writes its table for docs/results.md, and a GPU check can call it on `cuda`.
"""
from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from omp_bench.methods.meanflow import MeanFlow, MeanFlowSettings

STEP_PRECISIONS = {  # name -> (train setting it stands for, how the step runs)
    "fp32": "train.tf32 false: IEEE float32",
    "tf32": "train.tf32 null: torch's CUDA default, cuDNN convolutions in TF32 (matmuls IEEE)",
    "bf16": "train.amp true: bf16 autocast of the forward passes (GroupNorm float32)",
}
DDE_PRECISIONS = ("fp32", "inherit")


# -- TF32 off CUDA ---------------------------------------------------------------------------------------------
def tf32_round(x: torch.Tensor) -> torch.Tensor:
    """float32 rounded to nearest on TF32's 10 explicit mantissa bits (the 13 low bits of 23 cleared); other dtypes
    as given. Ties round away from zero, which the test's magnitudes cannot tell from even."""
    if x.dtype != torch.float32:
        return x
    bits = x.contiguous().view(torch.int32)
    return ((bits + 0x1000) & ~0x1FFF).view(torch.float32)


def _is_tf32(backend, parent) -> bool:
    """A backend's fp32_precision, 'none' meaning its parent's (torch's hierarchy of precision flags)."""
    value = backend.fp32_precision
    while value == "none" and parent:
        value, parent = parent[0].fp32_precision, parent[1:]
    return value == "tf32"


def conv_runs_tf32() -> bool:
    return _is_tf32(torch.backends.cudnn.conv, (torch.backends.cudnn, torch.backends))


def matmul_runs_tf32() -> bool:
    return _is_tf32(torch.backends.cuda.matmul, (torch.backends,))


_aten = torch.ops.aten
# operator -> the positions of the two operands a TF32 kernel rounds
_CONVOLUTIONS = {_aten.convolution.default: (0, 1)}
_MATMULS = {_aten.mm.default: (0, 1), _aten.bmm.default: (0, 1), _aten.addmm.default: (1, 2),
            _aten.baddbmm.default: (1, 2)}


class emulated_cuda(TorchDispatchMode):
    """CUDA's precision off CUDA. Float32 convolutions and matmuls see TF32-rounded operands while torch's flag for
    them asks for TF32 (read at each call, so a region that sets them to IEEE runs IEEE); below autocast, so a bf16
    operand is left alone. And a bf16 GroupNorm runs in float32, as CUDA autocast's float32 list has it (CPU
    autocast's has not)."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        operands = (_CONVOLUTIONS.get(func) if conv_runs_tf32() else None) or (
            _MATMULS.get(func) if matmul_runs_tf32() else None)
        if operands:
            args = tuple(tf32_round(a) if i in operands else a for i, a in enumerate(args))
        elif func is _aten.native_group_norm.default and args[0].dtype == torch.bfloat16:
            args = tuple(a.float() if isinstance(a, torch.Tensor) else a for a in args)
        return func(*args, **kwargs)


@contextlib.contextmanager
def step_precision(name: str, device: torch.device | str, emulate_tf32: bool | None = None):
    """The precision a training step runs at (STEP_PRECISIONS), as train.tf32 / train.amp set it; the flags are
    restored after. emulate_tf32 None: emulated off CUDA (`emulated_cuda`), CUDA's own on CUDA."""
    if name not in STEP_PRECISIONS:
        raise ValueError(f"step precision {name!r}; allowed: {', '.join(STEP_PRECISIONS)}")
    device_type = torch.device(device).type
    emulate = device_type != "cuda" if emulate_tf32 is None else emulate_tf32
    matmul, conv = torch.backends.cuda.matmul, torch.backends.cudnn.conv
    saved = matmul.fp32_precision, conv.fp32_precision
    matmul.fp32_precision, conv.fp32_precision = ("ieee", "tf32") if name == "tf32" else ("ieee", "ieee")
    try:
        with contextlib.ExitStack() as stack:
            if emulate:
                stack.enter_context(emulated_cuda())
            if name == "bf16":
                stack.enter_context(torch.autocast(device_type, dtype=torch.bfloat16))
            yield
    finally:
        matmul.fp32_precision, conv.fp32_precision = saved


# -- the measurement -------------------------------------------------------------------------------------------
PAPER_UNET = {"down_dims": (512, 1024, 2048), "kernel_size": 5, "n_groups": 8, "step_embed_dim": 128,
              "blocks_per_stage": 2, "mid_blocks": 2}  # NetworkConfig's defaults: the paper's (DP3's) UNet


@dataclass
class Case:
    """A UNet with random weights and a batch of moving samples (r < t) of a MeanFlow objective's inputs."""
    net: torch.nn.Module
    z: torch.Tensor
    r: torch.Tensor
    t: torch.Tensor
    cond: torch.Tensor
    v: torch.Tensor


def case(down_dims=PAPER_UNET["down_dims"], batch: int = 8, device="cpu", seed: int = 0, action_dim: int = 4,
         horizon: int = 4, cond_dim: int = 256, **unet) -> Case:
    """The paper's UNet (cuDNN's nn.Conv1d form, what `conv_impl: auto` picks on CUDA) at `down_dims`, seeded, on
    Meta-World's shapes (4 action dims, horizon 4, the DP3 encoder's 2 x 128 features), and a seeded batch:
    actions in [-1, 1], Gaussian noise, t in [0.1, 0.9], r in [0, t)."""
    from omp_bench.model.unet1d import ConditionalUnet1D

    settings = {**PAPER_UNET, **unet, "down_dims": tuple(down_dims)}
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = ConditionalUnet1D(action_dim, cond_dim, use_r_embedding=True, conv_impl="torch", **settings).eval()
    x = torch.rand(batch, horizon, action_dim, generator=gen) * 2 - 1
    e = torch.randn(batch, horizon, action_dim, generator=gen)
    t = torch.rand(batch, generator=gen) * 0.8 + 0.1
    r = t * torch.rand(batch, generator=gen) * 0.99
    z = (1 - t.view(-1, 1, 1)) * x + t.view(-1, 1, 1) * e
    cond = torch.randn(batch, cond_dim, generator=gen)
    tensors = [a.to(device) for a in (z, r, t, cond, e - x)]
    return Case(net.to(device), *tensors)


@dataclass
class Errors:
    dudt: float  # ||du/dt - reference|| / ||reference|| over the batch, along the reference's own tangent
    target: float  # the same for the target v_hat - (t - r) du/dt, the step computing its own v_hat


def _relative(a: torch.Tensor, ref: torch.Tensor) -> float:
    return float((a.double() - ref).norm() / ref.norm())


def reference(c: Case, objective: MeanFlow) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(tangent, du/dt, target) in float64: forward-mode JVP of a float64 copy of the network, no rounding of note."""
    net = copy.deepcopy(c.net).double()
    z, r, t, cond, v = (a.double() for a in (c.z, c.r, c.t, c.cond, c.v))
    s = objective.settings
    with torch.no_grad():
        w = s.guidance_w
        v_hat = w * v + (1 - w) * objective.u(net, z, t, t, cond) if w != 1.0 else v
        tangent = v_hat if s.dde_tangent == "v_hat" else v
        dudt = torch.func.jvp(lambda z_, t_: objective.u(net, z_, r, t_, cond), (z, t),
                              (tangent, torch.ones_like(t)))[1]
    return tangent, dudt, v_hat - (t - r).view(-1, 1, 1) * dudt


def dudt_error(c: Case, epsilon: float = 0.005, step: str = "fp32", dde_precision: str = "fp32",
               emulate_tf32: bool | None = None, ref=None, **objective) -> Errors:
    """OMP-DDE's du/dt and target on case `c` under the step precision `step` (STEP_PRECISIONS) with
    objective.dde_precision `dde_precision`, against the float64 reference (`reference(c, ...)`; pass it to reuse
    it across calls). `objective`: other MeanFlow settings (guidance_w, dde_tangent; MP1's defaults otherwise).
    On CUDA the step's TF32 is the hardware's, elsewhere emulated (emulate_tf32 None)."""
    obj = MeanFlow(MeanFlowSettings(derivative="dde", epsilon=epsilon, dde_precision=dde_precision, **objective))
    tangent, dudt_ref, target_ref = ref if ref is not None else reference(c, obj)
    with torch.no_grad(), step_precision(step, c.z.device, emulate_tf32):
        dudt = obj.dudt(c.net, c.z, c.r, c.t, c.cond, tangent.float())
        _, target, _ = obj.target(c.net, c.z, c.r, c.t, c.cond, c.v)
    return Errors(_relative(dudt, dudt_ref), _relative(target, target_ref))


def table(c: Case, epsilons=(5e-3, 1e-3, 1e-4), emulate_tf32: bool | None = None) -> list[dict]:
    """One row per (step precision, dde_precision): the du/dt and target errors at each epsilon."""
    ref = reference(c, MeanFlow(MeanFlowSettings(derivative="dde")))
    return [{"step": step, "dde_precision": dde, **{eps: dudt_error(c, eps, step, dde, emulate_tf32, ref)
                                                     for eps in epsilons}}
            for step in STEP_PRECISIONS for dde in DDE_PRECISIONS]


def markdown(rows: list[dict], epsilons) -> str:
    head = " | ".join(f"eps {e:g}: du/dt / target" for e in epsilons)
    lines = [f"| step precision | objective.dde_precision | {head} |", "|---|---|" + "---|" * len(epsilons)]
    for row in rows:
        cells = " | ".join(f"{row[e].dudt:.2g} / {row[e].target:.2g}" for e in epsilons)
        lines.append(f"| {row['step']} | {row['dde_precision']} | {cells} |")
    return "\n".join(lines) + "\n"
