import pytest
import torch

from omp_bench.methods import registry as methods
from omp_bench.methods.losses import adaptive_l2, directional_alignment, dispersive
from omp_bench.methods.meanflow import MeanFlow, MeanFlowSettings


def test_jvp_and_dde_derivatives_agree_with_a_float64_reference(tiny_unet):
    """du/dt itself, not only the target (where it is a few % of the norm and a one-sided difference or a 2% scaling
    would pass): OMP-JVP's one forward-mode pass and OMP-DDE's central difference, as training calls them, against
    forward-mode AD of a float64 copy of the network, along the same tangent v_hat (MP1's guidance w = 2).
    Measured: JVP 7.9e-7, DDE 1.5e-4 (eps 5e-3: the difference's truncation); a forward difference 9.1e-3 and a
    du/dt scaled by 0.98 2.0e-2, so the bound 2e-3 tells both from the real one (tests/mutants has both)."""
    from omp_bench.bench.dde_precision import Case, reference

    net = tiny_unet(cond_dim=16, down_dims=(32, 64, 128), conv_impl="unfold")
    gen = torch.Generator().manual_seed(1)
    b = 16
    z, v, cond = (torch.randn(*shape, generator=gen) for shape in ((b, 4, 4), (b, 4, 4), (b, 16)))
    t = torch.rand(b, generator=gen) * 0.8 + 0.1
    r = t * torch.rand(b, generator=gen) * 0.99  # every sample moving: du/dt counts everywhere
    out = {}
    for derivative in ("jvp", "dde"):
        obj = MeanFlow(MeanFlowSettings(derivative=derivative, epsilon=0.005))
        v_hat, dudt_ref, target_ref = reference(Case(net, z, r, t, cond, v), obj)
        _, dudt, _ = obj.u_with_derivative(net, z, r, t, cond, v, v_hat.float())
        _, target, _ = obj.target(net, z, r, t, cond, v)
        out[derivative] = (float((dudt.double() - dudt_ref).norm() / dudt_ref.norm()),
                           float((target.double() - target_ref).norm() / target_ref.norm()))
    assert out["jvp"][0] < 1e-5 and out["jvp"][1] < 1e-6, out
    assert out["dde"][0] < 2e-3 and out["dde"][1] < 5e-5, out  # targets: 3.8e-6; the mutants' 2.3e-4, 6.8e-4
    assert dudt_ref.norm() > 0.1 * v.norm() and (target_ref - v_hat).norm() > 1e-2 * v_hat.norm()  # not trivial


def test_dde_precision_fp32_runs_the_difference_at_ieee_float32_under_bf16_autocast(tiny_unet):
    """objective.dde_precision fp32: under the step's bf16 autocast (CPU's is real) both DDE passes run at float32,
    the condition from autocast (bf16) lifted to float32: du/dt is the float32 step's exactly. inherit follows
    autocast (the du/dt is then bf16's). The step's flags are as they were after, and a device without autocast
    (meta, a CUDA stand-in) runs."""
    net = tiny_unet(cond_dim=16, down_dims=(16, 32, 64), conv_impl="torch")
    torch.manual_seed(6)
    b = 4
    z, v, cond = torch.randn(b, 4, 4), torch.randn(b, 4, 4), torch.randn(b, 16)
    t, r = torch.rand(b) * 0.8 + 0.1, torch.zeros(b)
    settings = {"derivative": "dde", "guidance_w": 1.0}
    ieee = MeanFlow(MeanFlowSettings(**settings, dde_precision="fp32"))
    inherit = MeanFlow(MeanFlowSettings(**settings, dde_precision="inherit"))
    plain = ieee.dudt(net, z, r, t, cond.bfloat16().float(), v)
    flags = torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(ieee.dudt(net, z, r, t, cond.bfloat16(), v), plain)
        assert torch.is_autocast_enabled("cpu")  # restored after the passes
        rounded = inherit.dudt(net, z, r, t, cond.bfloat16(), v)
    assert (torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision) == flags
    assert (rounded.float() - plain).norm() > 1e-2 * plain.norm()  # bf16 outputs differenced
    meta = tiny_unet(cond_dim=16, down_dims=(16, 32, 64), conv_impl="torch").to("meta")
    out = ieee.dudt(meta, *(a.to("meta") for a in (z, r, t, cond, v)))
    assert out.device.type == "meta" and out.shape == z.shape


def test_directional_alignment_gradient_does_not_starve_for_slow_targets():
    """As ||v|| -> 0 the MSE gradient on a misaligned u vanishes with it; DA's does not."""
    angle = torch.tensor(1.0)
    grads = {}
    for scale in (1.0, 1e-2, 1e-4):
        v = scale * torch.tensor([[1.0, 0.0]])
        u = (scale * torch.stack([angle.cos(), angle.sin()])[None]).requires_grad_(True)
        (g_mse,) = torch.autograd.grad(((u - v) ** 2).mean(), u)
        u2 = torch.stack([angle.cos(), angle.sin()])[None].requires_grad_(True)  # same u norm for DA
        (g_da,) = torch.autograd.grad(directional_alignment(u2, v), u2)
        grads[scale] = (g_mse.norm().item(), g_da.norm().item())
    assert grads[1e-4][0] < 1e-3 * grads[1.0][0]  # MSE starves
    assert abs(grads[1e-4][1] - grads[1.0][1]) < 0.05 * grads[1.0][1]  # DA does not
    assert grads[1e-4][1] > 0.1


def test_adaptive_weight_is_detached_and_bounded():
    err = torch.randn(8, 4, 4, requires_grad=True)
    loss = adaptive_l2(err, p=0.5, c=1e-3)
    loss.backward()
    d = err.detach().flatten(1).pow(2).mean(1)
    expected = (d / (d + 1e-3).sqrt()).mean()
    torch.testing.assert_close(loss.detach(), expected)


def test_unknown_objective_setting_is_refused():
    import pytest

    from omp_bench.core.errors import UserError

    with pytest.raises(UserError, match="lambda_daa"):
        methods.get("omp-dde").objective_settings({"lambda_daa": 1.0})


def test_one_step_sample_calls_the_network_nfe_times(tiny_unet):
    net = tiny_unet(cond_dim=16, down_dims=(16, 32, 64))
    calls = []
    net.register_forward_hook(lambda *a: calls.append(1))
    obj = MeanFlow(MeanFlowSettings())
    obj.sample(net, torch.randn(2, 4, 4), torch.randn(2, 16))
    assert len(calls) == obj.nfe == 1


def test_one_forward_mode_pass_equals_a_no_grad_jvp_plus_a_forward_in_values_and_gradients(tiny_unet):
    """OMP-JVP's one pass (u trained, du/dt detached) against the two-pass form, on both convolution forms, with
    static (r = t) samples in the batch: same u, du/dt, target, features and weight gradients."""
    for conv_impl in ("unfold", "torch"):
        net = tiny_unet(cond_dim=16, down_dims=(16, 32, 64), conv_impl=conv_impl)
        obj = MeanFlow(MeanFlowSettings(derivative="jvp", guidance_w=1.0))
        torch.manual_seed(4)
        b = 8
        z, v, cond = torch.randn(b, 4, 4), torch.randn(b, 4, 4), torch.randn(b, 16, requires_grad=True)
        t = torch.rand(b) * 0.8 + 0.1
        r = torch.where(torch.arange(b) % 2 == 0, t, t * 0.3)
        grads = {}
        for form in ("one pass", "two passes"):
            net.zero_grad(set_to_none=True)
            if form == "one pass":
                u, d, feats = obj.u_and_dudt(net, z, r, t, cond, v)
                d = torch.where((t > r).view(-1, 1, 1), d, 0.0)  # as target() uses it
                _, tgt, _ = obj.target(net, z, r, t, cond, v)
            else:  # the two-pass form (TiM's; omp-bench's before issue 16, and on a compiled UNet)
                moving = t > r
                d = torch.zeros_like(z)
                d[moving] = obj.dudt(net, z[moving], r[moving], t[moving], cond[moving], v[moving])
                u, feats = obj.u(net, z, r, t, cond, return_features=True)
                tgt = v - (t - r).view(-1, 1, 1) * d
            assert u.requires_grad and not d.requires_grad
            loss = (u - tgt).square().mean() + sum(f.square().mean() for f in feats)
            loss.backward()
            grads[form] = (u.detach(), d, tgt, [f.detach() for f in feats],
                           [p.grad.clone() for p in net.parameters()])
        one, two = grads["one pass"], grads["two passes"]
        for a, b_ in zip(one[:3], two[:3]):
            torch.testing.assert_close(a, b_, rtol=1e-5, atol=1e-6)
        for a, b_ in zip(one[3] + one[4], two[3] + two[4]):
            torch.testing.assert_close(a, b_, rtol=1e-5, atol=1e-6)
        assert one[1].abs().max() > 1e-3  # du/dt is not trivially zero


def test_a_compiled_unet_takes_the_two_pass_jvp(tiny_unet):
    """torch.compile'd graphs have no forward-mode rule for dual numbers: OMP-JVP falls back to torch.func.jvp."""
    obj = MeanFlow(MeanFlowSettings(derivative="jvp"))
    net = tiny_unet(cond_dim=16)
    assert obj.one_pass_jvp(net)
    net.compile()  # marks the module; nothing is compiled until it is called
    assert not obj.one_pass_jvp(net)
    assert not MeanFlow(MeanFlowSettings(derivative="dde")).one_pass_jvp(tiny_unet(cond_dim=16))
    assert not MeanFlow(MeanFlowSettings(jvp_mode="forward-nograd")).one_pass_jvp(tiny_unet(cond_dim=16))


@pytest.mark.parametrize("guidance_w", [1.0, 2.0])  # MeanFlow's v, and MP1's registered v_hat target
def test_every_jvp_mode_gives_the_same_target_and_u(tiny_unet, guidance_w):
    """forward (one pass), forward-nograd (TiM's two passes) and mp1 (MP1's double backward): one quantity, three
    costs. The one check of the forward against the double-backward JVP (test_methods and this file had three)."""
    from omp_bench.methods.meanflow import JVP_MODES

    net = tiny_unet(cond_dim=16, down_dims=(16, 32, 64), conv_impl="unfold")
    torch.manual_seed(5)
    b = 8
    z, v, cond = torch.randn(b, 4, 4), torch.randn(b, 4, 4), torch.randn(b, 16)
    t = torch.rand(b) * 0.8 + 0.1
    r = torch.where(torch.arange(b) < 3, t, t * 0.5)  # r = t too, where the du/dt term vanishes
    out = {}
    for mode in JVP_MODES:
        obj = MeanFlow(MeanFlowSettings(jvp_mode=mode, guidance_w=guidance_w))
        u, tgt, feats = obj.target(net, z, r, t, cond, v)
        assert u.requires_grad and not tgt.requires_grad and len(feats) == 2
        out[mode] = (u.detach(), tgt, [f.detach() for f in feats])
    assert set(out) == {"forward", "forward-nograd", "mp1"}
    assert (out["forward"][1] - v)[3:].norm() > 1e-2 * v[3:].norm()  # the du/dt term is not trivially zero
    for mode in ("forward-nograd", "mp1"):
        torch.testing.assert_close(out[mode][0], out["forward"][0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out[mode][1], out["forward"][1], rtol=1e-4, atol=1e-5)
        for a, b_ in zip(out[mode][2], out["forward"][2]):
            torch.testing.assert_close(a, b_, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("norm", ["max", "dim"])
def test_dispersive_loss_of_one_or_two_samples_is_finite(norm):
    """A kept partial last batch can be a single sample: its only pair is itself (distance 0), loss log 1 = 0 with
    a zero gradient; two equal samples likewise (max-normalised by a clamped 0)."""
    one = torch.randn(1, 8, 3, requires_grad=True)
    same = torch.randn(1, 8, 3).repeat(2, 1, 1).requires_grad_()
    two = torch.randn(2, 8, 3, requires_grad=True)
    for f in (one, same, two):
        loss = dispersive([f, f * 2], norm=norm)
        loss.backward()
        assert torch.isfinite(loss) and torch.isfinite(f.grad).all()
    assert dispersive([one], norm=norm).item() == 0.0 and one.grad.abs().max() == 0
    assert dispersive([two], norm=norm).item() < 0  # two distinct samples are pushed apart
