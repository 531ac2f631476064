"""The paper's protocol as the references ran it (issue 11): each setting, its default, and that a changed setting
reaches the demo cache key and the run's config hash."""
import math
import subprocess
import sys

import pytest
import torch
import yaml

from omp_bench.core import config, precision
from omp_bench.core.config import resolve
from omp_bench.core.errors import UserError
from omp_bench.data.demos import DemoSettings
from omp_bench.run import train
from omp_bench.run.evaluate import FRESH_SEED_FLOOR, episode_seeds, evaluation_seeds
from omp_bench.run.step import optimisation, schedule_steps, train_step

# the settings every run used before issue 11: what an old run folder or cached dataset holds
OLD_PROTOCOL = {"env": {"episode_length": 200}, "data": {"points_stored": 1024},
                "train": {"grad_clip": 1.0}, "eval": {"fresh_seeds": False}}


# -- 1. gradient clipping ---------------------------------------------------------------------------------------
class _Steep(torch.nn.Module):
    """A loss whose gradient norm is 100: clipping at 1.0 would shrink it."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(4))

    def compute_loss(self, batch):
        loss = (self.w * batch["g"]).sum()
        return loss, {"loss": loss.item()}


def test_paper_profile_does_not_clip_and_the_step_leaves_the_gradient_whole():
    assert resolve("omp-dde", "metaworld-reach", 0, "paper").train.grad_clip is None
    assert resolve("mp1", "adroit-door", 0, "paper", {"train": {"grad_clip": 1.0}}).train.grad_clip == 1.0
    for clip, expected_norm in ((None, 100.0), (1.0, 1.0)):
        model = _Steep()
        opt = torch.optim.SGD(model.parameters(), lr=1.0)
        metrics = train_step(model, {"g": torch.full((4,), 50.0)}, opt, grad_clip=clip)
        assert metrics["grad_norm"] == pytest.approx(100.0)  # measured before any clipping
        assert model.w.grad.norm().item() == pytest.approx(expected_norm, rel=1e-5)
        assert model.w.detach().norm().item() == pytest.approx(expected_norm, rel=1e-5)  # the update SGD took


# -- 2, 3. per-task reference values: point counts and pen's episode length ------------------------------------
@pytest.mark.parametrize("task, stored, length", [("adroit-door", 512, 200), ("adroit-hammer", 512, 200),
                                                  ("adroit-pen", 512, 100), ("metaworld-reach", 1024, 200)])
def test_paper_uses_the_references_point_counts_and_episode_lengths(task, stored, length):
    cfg = resolve("omp-dde", task, 0, "paper")
    assert (cfg.data.points_stored, cfg.env.points, cfg.train.train_points) == (stored, 512, None)
    assert cfg.env.episode_length == length
    assert resolve("omp-dde", task, 0, "paper", {"env": {"episode_length": 200}}).env.episode_length == 200


def test_pen_env_runs_50_decisions_of_100_simulator_steps():
    from omp_bench.core.config import EnvConfig
    from omp_bench.envs import tasks

    env = tasks.make_env("adroit-pen", EnvConfig(), n_points=16)
    try:
        assert (env.env_steps, env.episode_length) == (100, 50)
    finally:
        env.close()


@pytest.mark.parametrize("task", ["adroit-pen", "adroit-door", "metaworld-reach"])
def test_an_old_cached_dataset_or_run_folder_is_never_reused_for_the_new_protocol(tmp_path, task):
    new = resolve("omp-dde", task, 0, "paper")
    old = resolve("omp-dde", task, 0, "paper", OLD_PROTOCOL)
    assert old.config_hash() != new.config_hash()
    if task.startswith("adroit"):  # Meta-World's demos were already the references' (1024 points, 200 steps)
        assert DemoSettings.from_run(old).path() != DemoSettings.from_run(new).path()
    train.prepare_run_dir(old, tmp_path / "run")
    with pytest.raises(UserError, match="holds a different config"):
        train.prepare_run_dir(new, tmp_path / "run")


def test_every_new_setting_moves_the_config_hash():
    base = resolve("omp-dde", "adroit-hammer", 0, "paper")
    changes = [{"train": {"lr_schedule_epochs": 5000}}, {"train": {"tf32": True}}, {"train": {"tf32": False}},
               {"eval": {"fresh_seeds": False}}, {"train": {"grad_clip": 1.0}}, {"data": {"points_stored": 1024}},
               {"env": {"episode_length": 100}}, {"objective": {"adaptive_p": 1.0}}]
    hashes = {resolve("omp-dde", "adroit-hammer", 0, "paper", c).config_hash() for c in changes}
    assert len(hashes) == len(changes) and base.config_hash() not in hashes
    dp3 = resolve("dp3", "adroit-hammer", 0, "paper")
    assert resolve("dp3", "adroit-hammer", 0, "paper", {"objective": {"legacy_ddim": True}}).config_hash() != \
        dp3.config_hash()


def test_a_sweep_gives_pen_its_own_episode_length(tmp_path):
    from omp_bench.sweep import sweeper

    runs = sweeper.plan(sweeper.SweepSpec(tasks=["adroit-hammer", "adroit-pen"], methods=["omp-dde"], seeds=[0],
                                          profile="paper", results=tmp_path))
    by_task = {r.task: r for r in runs}
    assert (by_task["adroit-hammer"].cfg.env.episode_length, by_task["adroit-pen"].cfg.env.episode_length) == \
        (200, 100)
    assert by_task["adroit-pen"].hash == resolve("omp-dde", "adroit-pen", 0, "paper").config_hash()


# -- 4. evaluation seeds ----------------------------------------------------------------------------------------
def test_fresh_seeds_are_new_at_every_evaluation_yet_a_function_of_run_seed_and_epoch():
    cfg = resolve("omp-dde", "metaworld-reach", 10, "paper")
    s0, kind = evaluation_seeds(cfg, 0)
    s200, _ = evaluation_seeds(cfg, 200)
    assert kind == "fresh" and len(s0) == len(set(s0)) == cfg.eval.episodes
    assert not set(s0) & set(s200)
    assert evaluation_seeds(cfg, 200)[0] == s200  # replayable from the recorded (run seed, epoch)
    other_run = resolve("omp-dde", "metaworld-reach", 20, "paper")
    assert not set(evaluation_seeds(other_run, 200)[0]) & set(s200)
    assert all(FRESH_SEED_FLOOR <= s < 2 * FRESH_SEED_FLOOR for s in s0 + s200)  # above fixed and demo seeds
    clean = resolve("omp-dde", "metaworld-reach", 10, "clean")
    assert evaluation_seeds(clean, 0) == evaluation_seeds(clean, 200) == (episode_seeds(clean, 20), "fixed")


def test_profiles_extend_paper_and_refuse_a_cycle(tmp_path):
    clean = resolve("omp-dde", "adroit-pen", 0, "clean").to_dict()
    paper = resolve("omp-dde", "adroit-pen", 0, "paper").to_dict()
    assert clean["eval"].pop("fresh_seeds") is False and paper["eval"].pop("fresh_seeds") is True
    assert {k: v for k, v in clean.items() if k != "profile"} == {k: v for k, v in paper.items() if k != "profile"}
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(f"extends: {b}\n")
    b.write_text(f"extends: {a}\n")
    with pytest.raises(UserError, match="extends itself"):
        config.load_profile(str(a))


# -- 5. TF32 ----------------------------------------------------------------------------------------------------
@pytest.fixture
def restore_tf32():
    matmul, conv = torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision
    yield
    torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision = matmul, conv


def test_tf32_setting_sets_torchs_flags_and_the_record_says_what_ran(restore_tf32):
    from omp_bench.core import stack

    torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision = "none", "tf32"
    precision.apply_tf32(None)  # leaves torch's defaults: matmul IEEE ("none" inherits it), cuDNN conv TF32
    default = precision.effective("cuda")
    assert (default["matmul"], default["conv"]) == ("ieee", "tf32")
    precision.apply_tf32(True)
    assert (torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision) == ("tf32", "tf32")
    assert precision.effective("cuda")["matmul"] == precision.effective("cuda")["conv"] == "tf32"
    assert precision.effective("cpu")["matmul"] == "ieee"  # TF32 never applies on a CPU
    precision.apply_tf32(False)
    assert (torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision) == ("ieee", "ieee")
    record = stack.stack("cuda")["precision"]
    assert (record["matmul"], record["conv"], record["cudnn_conv_fp32_precision"]) == ("ieee", "ieee", "ieee")
    assert precision.describe(record) == "float32 matmul ieee, conv ieee"
    assert record["autocast"] is None


def test_the_unfold_convolutions_run_at_the_matmul_precision_and_the_record_says_so(restore_tf32):
    """Fails on the code before conv_impl reached the record: a CUDA run with conv_impl=unfold was recorded as TF32
    convolutions (cuDNN's flag), though its convolutions are matmuls at IEEE float32."""
    from omp_bench.core import stack

    torch.backends.cuda.matmul.fp32_precision, torch.backends.cudnn.conv.fp32_precision = "none", "tf32"
    assert precision.effective("cuda", conv_impl="torch")["conv"] == "tf32"  # cuDNN, at its default
    unfold = stack.stack("cuda", conv_impl="unfold")["precision"]
    assert (unfold["matmul"], unfold["conv"], unfold["conv_impl"]) == ("ieee", "ieee", "unfold")
    torch.backends.cuda.matmul.fp32_precision = "tf32"
    assert precision.effective("cuda", conv_impl="unfold")["conv"] == "tf32"  # the matmuls' TF32 is its TF32


def test_a_run_trained_under_bf16_autocast_says_so_in_its_record_and_caption():
    """train.amp reaches environment.json and the caption: a bf16 run must not be captioned as float32."""
    from omp_bench.core import stack

    record = stack.stack("cpu", autocast="bf16")["precision"]
    assert precision.describe(record) == ("bf16 autocast of the forward passes (weights and optimiser float32 "
                                          "matmul ieee, conv ieee)")
    old_record = {k: v for k, v in record.items() if k != "autocast"}  # written before the key existed
    assert precision.describe(old_record) == "float32 matmul ieee, conv ieee"


def test_an_omp_dde_run_says_at_what_precision_its_difference_passes_ran():
    """objective.dde_precision reaches environment.json and the caption (tables, --stats, figures read describe)."""
    from omp_bench.core import stack

    fp32 = stack.stack("cpu", autocast="bf16", dde_precision="fp32")["precision"]
    assert precision.describe(fp32) == ("bf16 autocast of the forward passes (weights and optimiser float32 matmul "
                                        "ieee, conv ieee); OMP-DDE's du/dt passes IEEE float32 "
                                        "(objective.dde_precision fp32)")
    inherit = stack.stack("cpu", dde_precision="inherit")["precision"]
    assert precision.describe(inherit) == ("float32 matmul ieee, conv ieee; OMP-DDE's du/dt passes at the step's "
                                           "precision (objective.dde_precision inherit)")
    assert stack.stack("cpu")["precision"]["dde_precision"] is None  # a JVP or another method: nothing said
    assert "OMP-DDE" not in precision.describe(stack.stack("cpu")["precision"])


# -- 6. DP3's legacy DDIM step ----------------------------------------------------------------------------------
def test_legacy_ddim_step_is_diffusers_0_11_1s_formula():
    from baselines.dp3 import legacy_ddim_step

    spec_settings = resolve("dp3", "metaworld-reach", 0, "paper", {"objective": {"legacy_ddim": True}}).objective
    from omp_bench.methods import registry

    objective = registry.get("dp3").build(spec_settings)
    sched = objective.scheduler
    x0_hat = torch.linspace(-2.0, 2.0, 24).reshape(1, 4, 6)  # partly outside the clip range
    z = torch.randn(1, 4, 6, generator=torch.Generator().manual_seed(0))
    for k, prev in ((90, 80), (10, 0)):
        abar_prev = float(sched.alphas_cumprod[prev])
        by_hand = math.sqrt(abar_prev) * x0_hat.clamp(-1, 1) + math.sqrt(1 - abar_prev) * x0_hat
        assert torch.allclose(legacy_ddim_step(sched, x0_hat, k), by_hand, atol=1e-6)
        correct = sched.step(x0_hat, torch.tensor(k), z).prev_sample  # today's diffusers: eps from (z, x0)
        assert not torch.allclose(correct, by_hand, atol=1e-3)
    # the last step (timestep 0) lands on final_alpha_cumprod = 1: the clipped prediction itself
    assert torch.allclose(legacy_ddim_step(sched, x0_hat, 0), x0_hat.clamp(-1, 1))


def test_legacy_ddim_sampling_runs_the_legacy_step_and_refuses_epsilon_prediction():
    from omp_bench.methods import registry

    def net(z, k, cond):  # a denoiser whose x0 estimate depends on its input
        return 0.5 * z + 0.1 * k.float().view(-1, 1, 1) / 100

    noise = torch.randn(2, 4, 6, generator=torch.Generator().manual_seed(1))
    spec = registry.get("dp3")
    legacy = spec.build(spec.objective_settings({"legacy_ddim": True}))
    z = noise
    for k in (90, 80, 70, 60, 50, 40, 30, 20, 10, 0):  # 'leading' spacing of 10 steps
        x0 = net(z, torch.tensor([k, k]), None)
        abar_prev = float(legacy.scheduler.alphas_cumprod[k - 10]) if k >= 10 else 1.0
        z = math.sqrt(abar_prev) * x0.clamp(-1, 1) + math.sqrt(1 - abar_prev) * x0
    assert torch.allclose(legacy.sample(net, noise, None), z, atol=1e-6)
    assert not torch.allclose(spec.build(spec.objective_settings({})).sample(net, noise, None), z, atol=1e-3)
    with pytest.raises(UserError, match="prediction_type 'sample' only"):
        resolve("dp3", "metaworld-reach", 0, "paper", {"objective": {"legacy_ddim": True,
                                                                     "prediction_type": "epsilon"}})


# -- 7. MP1's budget ----------------------------------------------------------------------------------------------
def test_mp1_code_profile_trains_1005_epochs_of_a_3000_epoch_schedule():
    for task in ("metaworld-reach", "adroit-door"):
        cfg = resolve("mp1", task, 0, "mp1-code")
        assert (cfg.epochs, cfg.train.lr_schedule_epochs, cfg.data.demos, cfg.data.holdout_validation) == \
            (1005, 3000, 20, True)
    steps_per_epoch = 31

    def final_lr(cfg):
        _, sched, _ = optimisation(cfg, torch.nn.Linear(1, 1), schedule_steps(cfg, steps_per_epoch))
        return sched.lr_lambdas[0](cfg.epochs * steps_per_epoch) * cfg.train.lr

    assert final_lr(cfg) == pytest.approx(0.76e-4, abs=0.02e-4)  # never annealed, as the audit found
    assert final_lr(resolve("mp1", "metaworld-reach", 0, "paper")) == 0
    with pytest.raises(UserError, match="lr_schedule_epochs=500 must be >= the run's 1000 epochs"):
        resolve("mp1", "metaworld-reach", 0, "paper", {"train": {"lr_schedule_epochs": 500}})


# -- 8. Meta-World's reference success rule -------------------------------------------------------------------
def test_reference_success_rule_follows_the_execution_horizon():
    from omp_bench.envs.metaworld import reference_success

    flags = [False] * 16
    flags[4] = True  # first step of the second chunk of 4: the wrapper never reports it
    assert not reference_success(flags, n_obs_steps=2, n_action_steps=4)
    assert reference_success(flags, n_obs_steps=2, n_action_steps=3)  # step 4 is the 2nd of chunk [3, 6)
    flags = [False] * 16
    flags[6] = True  # the last 2 of a chunk of 4 ([4, 8)) and of a chunk of 8 ([0, 8)) are steps 6 and 7
    assert reference_success(flags, 2, 4) and reference_success(flags, 2, 8)
    flags[6], flags[5] = False, True  # step 5: unseen in chunks of 4 or 8, the 3rd of chunk [3, 6) in chunks of 3
    assert not reference_success(flags, 2, 8) and not reference_success(flags, 2, 4)
    assert reference_success(flags, 2, 3)
    assert reference_success([False, True, False], 2, 1)  # n_action_steps <= n_obs_steps: every step counts
    assert reference_success([False] * 6 + [True], 2, 3)  # the cut-off last chunk counts too


def test_the_evaluators_metaworld_env_counts_chunks_of_the_runs_horizon():
    from omp_bench.run.evaluate import Evaluator

    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke",
                  {"horizon": {"horizon": 16, "n_obs_steps": 2, "n_action_steps": 8},
                   "network": {"down_dims": [32, 64]}, "env": {"success_rule": "reference"}})
    evaluator = Evaluator(cfg, "cpu")
    try:
        env = evaluator.env
        assert (env.n_obs_steps, env.n_action_steps) == (2, 8)
        flags = [False] * 16
        flags[4] = True  # the old rule (every step but each 3rd) counted it; chunks of 8 report steps 6, 7 only
        assert env.episode_success(flags) == 0.0
        flags[7] = True
        assert env.episode_success(flags) == 1.0
    finally:
        evaluator.close()


# -- 9. names -----------------------------------------------------------------------------------------------------
def test_adaptive_gamma_is_refused_with_its_new_name(tmp_path):
    assert resolve("mp1", "metaworld-reach", 0, "paper").objective["adaptive_p"] == 0.5
    with pytest.raises(UserError, match=r"objective.adaptive_gamma was renamed objective.adaptive_p"):
        resolve("mp1", "metaworld-reach", 0, "paper", {"objective": {"adaptive_gamma": 0.5}})
    (tmp_path / "old.yaml").write_text("extends: paper\nobjective: {adaptive_gamma: 1.0}\n")
    with pytest.raises(UserError, match="renamed objective.adaptive_p"):
        resolve("omp-jvp", "metaworld-reach", 0, str(tmp_path / "old.yaml"))


# -- 11. omp-bench config -------------------------------------------------------------------------------------------
def test_config_command_prints_the_resolved_settings_and_their_hash():
    res = subprocess.run([sys.executable, "-m", "omp_bench.cli", "config", "--method", "omp-dde", "--task",
                          "adroit-pen", "--profile", "mp1-code", "--set", "train.tf32=false"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    expected = resolve("omp-dde", "adroit-pen", 0, "mp1-code", {"train": {"tf32": False}})
    assert yaml.safe_load(res.stdout) == expected.to_dict()
    assert res.stderr.strip() == f"config hash {expected.config_hash()}"


# -- 12. the quick profile's Adroit budget ------------------------------------------------------------------------
def test_quick_profile_keeps_the_papers_adroit_epoch_ratio():
    paper = [resolve("omp-dde", t, 0, "paper").epochs for t in ("adroit-hammer", "metaworld-reach")]
    quick = [resolve("omp-dde", t, 0, "quick").epochs for t in ("adroit-hammer", "metaworld-reach")]
    assert paper[0] / paper[1] == quick[0] / quick[1] == 3
