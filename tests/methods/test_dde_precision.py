"""objective.dde_precision keeps OMP-DDE's du/dt honest whatever precision the step runs at (issue 20, item 2).

Measured on the paper UNet's architecture (kernel 5, 8 groups, 2 blocks a stage, 2 mid blocks, a 128-dim step
embedding, cuDNN's nn.Conv1d form that `conv_impl: auto` picks on CUDA) at 1/8 of its widths, down_dims
(64, 128, 256): 5.5 M weights instead of 255 M, so the test takes seconds. The paper-size numbers are in
docs/results.md (`omp-bench bench dde-precision`). TF32 is emulated (bench/dde_precision.emulated_cuda: operands
rounded to 10 mantissa bits while torch's flag asks for TF32), bf16 is CPU's real autocast.
"""
import pytest
import torch

from omp_bench.bench import dde_precision as dp
from omp_bench.methods.meanflow import MeanFlow, MeanFlowSettings

EPS = 5e-3


@pytest.fixture(scope="module")
def paper_architecture():
    c = dp.case(down_dims=(64, 128, 256), batch=8)
    return c, dp.reference(c, MeanFlow(MeanFlowSettings(derivative="dde")))


@pytest.mark.parametrize("step", list(dp.STEP_PRECISIONS))
def test_fp32_dde_passes_keep_du_dt_whatever_the_step_precision(paper_architecture, step):
    c, ref = paper_architecture
    fp32 = dp.dudt_error(c, EPS, step, "fp32", ref=ref)
    assert fp32.dudt < 1e-2, fp32  # measured 4.3e-4 at every step precision (the difference's truncation error)
    assert fp32.target < 1e-2, fp32  # bf16: 1.5e-3, from guidance's u(z, t, t), which runs at the step's precision
    inherit = dp.dudt_error(c, EPS, step, "inherit", ref=ref)
    if step == "fp32":
        assert inherit == fp32  # nothing to switch off: the same passes
    else:  # the step's rounding, divided by 2 eps: measured du/dt 0.094 (TF32), 1.0 (bf16)
        assert inherit.dudt > 10 * fp32.dudt and inherit.dudt > 1e-2, (inherit, fp32)


def test_the_tf32_stand_in_rounds_what_the_flag_asks_for_and_nothing_else():
    flags = torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision
    x = torch.tensor([1.0 + 2 ** -11 + 2 ** -13, 1.0 + 2 ** -12, -3.0, 1e-30])
    assert dp.tf32_round(x).tolist() == [1.0 + 2 ** -10, 1.0, -3.0, dp.tf32_round(x)[3].item()]
    y = torch.randn(1000)
    assert ((dp.tf32_round(y) - y).abs() <= y.abs() * 2 ** -11).all()
    assert (dp.tf32_round(y).view(torch.int32) & 0x1FFF == 0).all()  # 10 explicit mantissa bits left
    conv = torch.nn.Conv1d(8, 8, 5, padding=2)
    inp = torch.randn(2, 8, 4)
    with torch.no_grad():
        exact = conv(inp)
        rounded = torch.nn.functional.conv1d(dp.tf32_round(inp), dp.tf32_round(conv.weight), conv.bias, padding=2)
        with dp.step_precision("tf32", "cpu"):
            assert torch.equal(conv(inp), rounded) and not torch.equal(rounded, exact)
            assert torch.equal(conv.bias @ torch.eye(8), conv.bias)  # matmuls stay IEEE (torch's CUDA default)
        with dp.step_precision("fp32", "cpu"):
            assert torch.equal(conv(inp), exact)
    assert (torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision) == flags
