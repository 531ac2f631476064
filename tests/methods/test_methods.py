"""Every registered method, end to end at a tiny size: it learns a conditional two-mode action distribution, its
Policy spends exactly its declared NFE per predicted chunk, and its config resolves under every profile."""
from __future__ import annotations

import functools

import pytest
import torch

from omp_bench.methods import registry as methods
from omp_bench.core.config import available_profiles, resolve
from omp_bench.core.errors import UserError
from omp_bench.run.step import train_step

# -- a synthetic conditional, two-mode action distribution ------------------------------------------------------
# The condition c in {-1, +1} is given as (c, -c). For each c the action chunk (T = 4 steps, A = 4 dims, constant
# over time) is one of two constant chunks, chosen at random: dims 0..2 = s * M (the mode, s = +-1) and dim 3 =
# c * M (follows the condition). A sample between the modes (s near 0) is the failure a mean-regressing or
# mode-averaging objective shows.
T, A, M = 4, 4, 0.8
BATCH, EVAL = 64, 512
# (steps, lr) per objective, tuned so each learns this data on one CPU thread in a few seconds. FlowPolicy's
# consistency loss moves its anchor (the data at r = 1) back through [0, 1] in delta-sized links, so it needs more.
BUDGET = {"flowpolicy": (600, 3e-3), "dp3": (200, 5e-3), "simple-dp3": (200, 5e-3)}
MEANFLOW_BUDGET = (300, 5e-3)  # omp-jvp, omp-dde, mp1 (and any new method without an entry)


def two_mode_batch(b: int, gen: torch.Generator):
    c = torch.randint(0, 2, (b,), generator=gen) * 2.0 - 1.0
    s = torch.randint(0, 2, (b,), generator=gen) * 2.0 - 1.0
    step = torch.cat([s[:, None].expand(b, A - 1), c[:, None]], dim=-1) * M
    return step[:, None, :].expand(b, T, A).contiguous(), torch.stack([c, -c], dim=-1), c


@functools.lru_cache(maxsize=None)
def trained_samples(method: str, overrides: tuple, tiny_unet):
    """Train the method's objective (its registered settings + overrides) on the two-mode data; sample EVAL
    chunks. Returns (samples, c). AdamW with a linear decay to 0 and MP1's grad-clip 1.0."""
    torch.set_num_threads(1)
    steps, lr = BUDGET.get(method, MEANFLOW_BUDGET)
    spec = methods.get(method)
    objective = spec.build(spec.objective_settings(dict(overrides)))
    model = ObjectiveOnNet(objective, tiny_unet(uses_r=objective.uses_r, conv_impl="unfold"))
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1.0 - i / steps)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    for i in range(steps):
        x, cond, _ = two_mode_batch(BATCH, gen)
        # training's step; no EMA: at a few hundred steps its warm-up average still lags the weights
        train_step(model, {"action": x, "cond": cond}, opt, sched, ema=None, grad_clip=1.0, step=i)
    _, cond, c = two_mode_batch(EVAL, gen)
    with torch.no_grad():
        out = objective.sample(model.net, torch.randn(EVAL, T, A, generator=gen), cond)
    return out, c


class ObjectiveOnNet(torch.nn.Module):
    """A bare objective on a tiny net, with the Policy's training interface (compute_loss on a batch), so the toy
    trains with run/step.py's train_step like any run."""

    def __init__(self, objective, net):
        super().__init__()
        self.objective, self.net = objective, net

    def compute_loss(self, batch: dict):
        return self.objective.loss(self.net, batch["action"], batch["cond"])


def mode_stats(out: torch.Tensor, c: torch.Tensor) -> dict:
    mode = out[..., : A - 1].mean((1, 2)) / M  # +-1 on a mode, 0 halfway between them
    follows = (out[..., -1].mean(1) * c) > M / 2
    return {"follows": follows.float().mean().item(),
            "off_middle": (mode.abs() > 0.5).float().mean().item(),  # nearer a mode than the midpoint
            "on_mode": ((mode.abs() - 1).abs() < 0.25).float().mean().item(),  # within M / 4 of a mode
            "mode_share": [(mode[c == k] > 0).float().mean().item() for k in (-1.0, 1.0)]}


# FlowPolicy trains here with Consistency-FM's stop-gradient on v_r, and is held to a one-step-consistency bar:
# (1) As FlowPolicy codes it (v_r with gradient), the loss's variance term penalises the Jacobian of f along the
#     direction in which the conditional velocity varies, i.e. across the modes, and training pulls samples to the
#     midpoint (test_flowpolicy_gradient_through_v_r_pulls_samples_between_the_modes pins that).
# (2) Its one-step sampler extrapolates the first segment's velocity linearly to t = 1: even the exact
#     consistency flow lands only about 90% of samples off the middle on this data (the curved two-mode ODE).
#     The learned one (600 steps) reaches about 0.7, and follows the condition a little less sharply.
# A mode-averaging objective scores off_middle near 0 (the faithful FlowPolicy: about 0.1).
OBJECTIVE_OVERRIDES = {"flowpolicy": (("stopgrad_vr", True),)}
BARS = {"flowpolicy": {"follows": 0.9, "off_middle": 0.6, "on_mode": 0.25}}  # others: DEFAULT_BARS
DEFAULT_BARS = {"follows": 0.95, "off_middle": 0.85, "on_mode": 0.6}


@pytest.mark.slow
@pytest.mark.parametrize("method", methods.names())
def test_samples_land_on_the_modes_and_follow_the_condition(tiny_unet, method):
    stats = mode_stats(*trained_samples(method, OBJECTIVE_OVERRIDES.get(method, ()), tiny_unet))
    bars = BARS.get(method, DEFAULT_BARS)
    for key, bar in bars.items():
        assert stats[key] > bar, (key, stats)
    assert all(0.2 < share < 0.8 for share in stats["mode_share"]), stats  # both modes, under each condition


@pytest.mark.slow
def test_flowpolicy_gradient_through_v_r_pulls_samples_between_the_modes(tiny_unet):
    """FlowPolicy's own setting (stopgrad_vr false) learns the condition but averages the modes, unlike
    Consistency-FM's stop-gradient; a regression test that the faithful quirk is what the benchmark runs."""
    faithful = mode_stats(*trained_samples("flowpolicy", (), tiny_unet))
    stopped = mode_stats(*trained_samples("flowpolicy", OBJECTIVE_OVERRIDES["flowpolicy"], tiny_unet))
    assert faithful["follows"] > 0.9, faithful
    assert faithful["off_middle"] < stopped["off_middle"] - 0.3, (faithful, stopped)


def test_flowpolicy_stopgrad_vr_changes_the_gradient_not_the_loss(tiny_unet):
    from baselines.flowpolicy import FlowPolicy, FlowPolicySettings

    x, cond, _ = two_mode_batch(16, torch.Generator().manual_seed(1))
    losses, grads = {}, {}
    for stop in (False, True):
        net = tiny_unet(uses_r=False, conv_impl="unfold")
        torch.manual_seed(2)
        loss, _ = FlowPolicy(FlowPolicySettings(stopgrad_vr=stop)).loss(net, x, cond)
        loss.backward()
        losses[stop] = loss.item()
        grads[stop] = torch.cat([p.grad.flatten() for p in net.parameters()])
    assert losses[False] == losses[True]
    assert not torch.allclose(grads[False], grads[True])


def test_flowpolicy_segments_and_one_step_sampler_follow_the_reference():
    from baselines.flowpolicy import FlowPolicy, FlowPolicySettings

    obj = FlowPolicy(FlowPolicySettings())
    t = torch.tensor([0.01, 0.3, 0.5, 0.5001, 0.99, 1.0])
    assert obj.segment_ends(t).tolist() == [0.5, 0.5, 0.5, 1.0, 1.0, 1.0]
    seen = []

    def net(z, t, cond):  # a constant velocity field: one Euler step of dt = 1 adds it once
        seen.append(t)
        return torch.ones_like(z)

    noise = torch.randn(3, T, A)
    out = obj.sample(net, noise, torch.zeros(3, 2))
    torch.testing.assert_close(out, noise + 1)
    torch.testing.assert_close(seen[0], torch.full((3,), 0.99))  # t = eps, scaled by 99


# -- NFE: UNet forward calls of one Policy.predict_action equal the declared NFE --------------------------------
def smoke_policy(method: str, overrides: dict | None = None):
    from omp_bench.model.policy import build_policy

    cfg = resolve(method, "metaworld-reach", 0, "smoke", overrides)
    policy = build_policy(cfg, action_dim=4, state_dim=9, device="cpu")
    gen = torch.Generator().manual_seed(0)
    policy.fit_normalizers(torch.rand(50, 4, generator=gen) * 2 - 1, torch.rand(50, 9, generator=gen),
                           torch.rand(50, 32, 3, generator=gen))
    return cfg, policy.eval()


def count_unet_calls(policy, batch: int = 3) -> tuple[int, dict]:
    to = policy.n_obs_steps
    obs = {"point_cloud": torch.rand(batch, to, 64, 3), "agent_pos": torch.rand(batch, to, 9)}
    calls = []
    handle = policy.unet.register_forward_hook(lambda *a: calls.append(1))
    try:
        out = policy.predict_action(obs)
    finally:
        handle.remove()
    return len(calls), out


@pytest.mark.parametrize("method, overrides, nfe", [
    *[(m, None, methods.get(m).nfe) for m in methods.names()],
    ("dp3", {"objective": {"inference_steps": 1, "timestep_spacing": "trailing"}}, 1),
    ("flowpolicy", {"objective": {"inference_steps": 2}}, 2),
    ("omp-dde", {"objective": {"sample_steps": 2}}, 2),
])
def test_predict_action_spends_exactly_the_declared_nfe(method, overrides, nfe):
    cfg, policy = smoke_policy(method, overrides)
    calls, out = count_unet_calls(policy)
    assert calls == policy.nfe == nfe
    assert out["action"].shape == (3, cfg.horizon.n_action_steps, 4)
    assert out["action_pred"].shape == (3, cfg.horizon.horizon, 4)
    assert torch.isfinite(out["action_pred"]).all()


def test_declared_nfe_of_the_paper_methods():
    paper = {"omp-jvp": 1, "omp-dde": 1, "mp1": 1, "flowpolicy": 1, "dp3": 10, "simple-dp3": 10}  # its Table 1
    assert {m: methods.get(m).nfe for m in paper} == paper


# -- a kept partial last batch (train.drop_last false) may hold 1 or 2 samples: every objective trains on it ----
@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("method, overrides", [
    *[(m, None) for m in methods.names()],
    ("mp1", {"objective": {"jvp_mode": "mp1"}}), ("omp-jvp", {"objective": {"jvp_mode": "forward-nograd"}}),
    ("omp-jvp", {"objective": {"disp_norm": "dim"}}),
])
def test_every_objective_trains_on_a_batch_of_one_or_two(method, overrides, batch):
    cfg, policy = smoke_policy(method, overrides)
    policy.train()
    gen = torch.Generator().manual_seed(batch)
    to = policy.n_obs_steps
    chunk = {"obs": {"point_cloud": torch.rand(batch, to, 64, 3, generator=gen),
                     "agent_pos": torch.rand(batch, to, 9, generator=gen)},
             "action": torch.rand(batch, cfg.horizon.horizon, 4, generator=gen) * 2 - 1}
    before = [p.detach().clone() for p in policy.parameters()]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    metrics = train_step(policy, chunk, optimizer, step=0)  # raises NonFiniteStep on a NaN loss or gradient
    assert all(torch.isfinite(torch.tensor(v)) for v in metrics.values() if isinstance(v, float)), metrics
    assert metrics["grad_norm"] > 0
    assert any(not torch.equal(a, p) for a, p in zip(before, policy.parameters()))
    if cfg.objective.get("lambda_disp"):
        assert "loss_disp" in metrics  # the dispersive term ran on the small batch


# -- DP3's scheduler --------------------------------------------------------------------------------------------
def test_dp3_samplers_keep_their_own_timesteps_when_interleaved():
    """diffusers' set_timesteps mutates its scheduler: two DP3 objectives with different step counts, sampled in
    turn, must each see their own timesteps every time."""
    spec = methods.get("dp3")
    ten = spec.build(spec.objective_settings({}))
    two = spec.build(spec.objective_settings({"inference_steps": 2, "timestep_spacing": "trailing"}))
    seen = []

    def net(z, t, cond):
        seen.append(int(t[0]))
        return torch.zeros_like(z)

    noise, cond = torch.randn(2, T, A), torch.zeros(2, 2)
    for obj, expected in ((ten, list(range(90, -1, -10))), (two, [99, 49]), (ten, list(range(90, -1, -10)))):
        seen.clear()
        obj.sample(net, noise, cond)
        assert seen == expected


def test_dp3_one_step_needs_trailing_spacing():
    with pytest.raises(UserError, match="timestep_spacing=trailing"):
        resolve("dp3", "metaworld-reach", 0, "smoke", {"objective": {"inference_steps": 1}})


def test_dp3_trains_on_the_clean_sample_at_every_step():
    """prediction_type 'sample': the loss is the MSE to the clean chunk, so a net that outputs x itself has 0 loss
    whatever the noise level."""
    spec = methods.get("dp3")
    obj = spec.build(spec.objective_settings({}))
    x, cond, _ = two_mode_batch(8, torch.Generator().manual_seed(0))
    loss, _ = obj.loss(lambda z, k, c: x, x, cond)
    assert loss.item() == 0.0


# -- config resolution ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("profile", available_profiles())
@pytest.mark.parametrize("method", methods.names())
def test_every_method_resolves_under_every_profile(method, profile):
    cfg = resolve(method, "metaworld-reach", 0, profile)
    assert cfg.method == method and cfg.objective == methods.get(method).objective_settings({})
    if method == "simple-dp3" and profile == "paper":
        assert cfg.network.down_dims == methods.SIMPLE_DP3_NETWORK["down_dims"]


@pytest.mark.parametrize("method, overrides", [
    ("omp-jvp", {"lambda_da": 0}), ("omp-jvp", {"lambda_disp": 0}), ("omp-dde", {"epsilon": 0.01}),
    ("mp1", {"jvp_mode": "mp1"}), ("flowpolicy", {"stopgrad_vr": True}), ("dp3", {"inference_steps": 5}),
])
def test_ablation_variants_are_settings(method, overrides):
    cfg = resolve(method, "metaworld-reach", 0, "quick", {"objective": overrides})
    assert {k: cfg.objective[k] for k in overrides} == overrides


def test_omp_jvp_without_directional_alignment_is_mp1():
    """The paper's "-L_DA" row equals MP1's: the two resolve to the same objective settings."""
    ablated = resolve("omp-jvp", "metaworld-reach", 0, "paper", {"objective": {"lambda_da": 0}})
    assert ablated.objective == resolve("mp1", "metaworld-reach", 0, "paper").objective


# -- MP1's registered objective: MeanFlow's target with guidance (v_hat), any JVP form ---------------------------
def test_mp1_registers_the_guided_target_in_every_jvp_form():
    """Its JVP forms give the same target (tests/methods/test_objectives.py checks them against each other)."""
    spec = methods.get("mp1")
    for mode in ("forward", "mp1"):
        settings = spec.build(spec.objective_settings({"jvp_mode": mode})).settings
        assert (settings.guidance_w, settings.jvp_mode, settings.derivative) == (2.0, mode, "jvp")


# -- a method describes itself ----------------------------------------------------------------------------------
def test_tables_name_and_order_methods_from_the_registry(monkeypatch):
    from omp_bench.methods.registry import MethodSpec

    assert methods.table_order() == ["DP3", "Simple DP3", "FlowPolicy", "MP1", "OMP-JVP", "OMP-DDE"]
    extra = {"late": MethodSpec("late", "baselines.mp1:MP1", "no order: comes last"),
             "early": MethodSpec("early", "baselines.mp1:MP1", "before DP3", display="Early", table_order=5)}
    monkeypatch.setattr(methods, "REGISTRY", {**methods.REGISTRY, **extra})
    assert methods.table_order()[:2] == ["Early", "DP3"] and methods.table_order()[-1] == "late"
    assert methods.display_names()["early"] == "Early"


def test_an_objective_without_its_contract_is_refused_at_definition():
    from omp_bench.methods.objective import Objective

    with pytest.raises(TypeError, match="Settings dataclass"):
        class NoSettings(Objective):  # noqa: F841 (defining it is the test)
            nfe = 1

            def loss(self, net, x, cond):
                return x.sum(), {}

            def sample(self, net, noise, cond):
                return noise

    class Partial(Objective):  # no sample: abstract, so it cannot be built
        Settings = methods.get("mp1").objective_class().Settings
        nfe = 1

        def loss(self, net, x, cond):
            return x.sum(), {}

    with pytest.raises(TypeError, match="abstract"):
        Partial(None)
