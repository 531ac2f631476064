"""The typed, bounded run config (pydantic): bad values refused at resolution with one line each, strict types,
cross-field rules, and the config hash of today's default configs unchanged by the typing."""
import pytest

from omp_bench.core.config import from_dict, parse_set, resolve
from omp_bench.core.errors import UserError

# Hashes computed before the settings were typed (stdlib dataclasses). A run folder is found by its hash, so
# these change only when a setting's value (or the set of settings) changes: then update them deliberately.
# Updated for issue 11 (new settings lr_schedule_epochs, tf32, fresh_seeds; grad_clip null; Adroit 512 points),
# then for issue 16 (new hashed settings train.amp and train.compile), then for train.drop_last: `paper` keeps the
# partial last batch now (a different run); the old behaviour (true) is left out of the hash, so the old hashes
# are those of drop_last true, and smoke (steps_per_epoch set: no last batch) keeps its hash; then for
# objective.dde_precision: OMP-DDE's difference passes at IEEE float32 by default (a different run on CUDA); the old
# behaviour (inherit) is left out of the hash, and so is the setting where du/dt is a JVP (OMP-JVP, MP1 keep theirs).
PINNED = [
    ("omp-dde", "metaworld-reach", "paper", {}, "ebb23d3c0efceefe"),
    ("omp-dde", "metaworld-reach", "paper", {"objective": {"dde_precision": "inherit"}}, "bb088257dbb3522c"),
    ("omp-jvp", "metaworld-reach", "paper", {"objective": {"dde_precision": "inherit"}}, "ba7f1ec5c69f8988"),
    ("omp-dde", "metaworld-reach", "paper", {"train": {"drop_last": True}, "objective": {"dde_precision": "inherit"}},
     "ecf33a93b5f47f48"),  # paper before drop_last
    ("mp1", "adroit-door", "smoke", {}, "8fefdd2a893214ea"),
    ("omp-jvp", "metaworld-reach", "paper", {"objective": {"lambda_da": 0}}, "7f9c0680c105b0b0"),  # an int 0
    ("flowpolicy", "adroit-door", "paper", {"horizon": {"horizon": 16, "n_action_steps": 8, "n_obs_steps": 2}},
     "dc5df7de61e1cbef"),
]


@pytest.mark.parametrize("method, task, profile, overrides, expected", PINNED)
def test_config_hash_of_default_configs_is_pinned(method, task, profile, overrides, expected):
    cfg = resolve(method, task, 0, profile, overrides)
    assert cfg.config_hash() == expected
    assert from_dict(cfg.to_dict()).config_hash() == expected  # a run folder's config reads back the same


@pytest.mark.parametrize("setting, message", [
    ("train.batch_size=0", "train.batch_size=0: must be >= 1"),
    ("train.epochs=-3", "train.epochs=-3: must be >= 1"),
    ("train.lr=abc", "train.lr='abc': must be a number"),
    ("train.lr=-1", "train.lr=-1: must be > 0"),
    ("train.lr=.nan", "train.lr=nan: must be a finite number"),
    ("train.batch_size='8'", "train.batch_size='8': must be an integer"),
    ("train.batch_size=8.0", "train.batch_size=8.0: must be an integer"),
    ("train.betas=[0.9]", "train.betas=[0.9]: must have at least 2 items"),
    ("train.ema_max=1.5", "train.ema_max=1.5: must be <= 1"),
    ("train.device=gpu", "train.device='gpu': allowed: auto, cpu, mps, cuda, cuda:N"),
    ("network.use_pc_color=1", "network.use_pc_color=1: must be true or false"),
    ("train.drop_last=keep", "train.drop_last='keep': must be true or false"),
    ("network.conv_impl=cudnn", "network.conv_impl='cudnn': allowed:"),
    ("network.down_dims=[64,abc]", "network.down_dims.1='abc': must be an integer"),
    ("network.kernel_size=4", "network.kernel_size=4 must be odd"),
    ("network.down_dims=[60,128]", "must all be multiples of network.n_groups=8"),
    ("horizon.horizon=2", "horizon.horizon=2 must be >= n_obs_steps - 1 + n_action_steps = 4"),
    ("horizon.horizon=6", "horizon.horizon=6 must be a multiple of 4"),
    ("data.points_stored=0", "data.points_stored=0: must be >= 1"),
    ("train.train_points=2000", "train.train_points=2000 must be <= data.points_stored=256"),
    ("env.success_rule=end", "env.success_rule='end' is not a metaworld rule; allowed: any, reference"),
    ("objective.epsilon=-0.1", "objective.epsilon=-0.1: must be > 0"),
    ("objective.flow_ratio=1.5", "objective.flow_ratio=1.5: must be <= 1"),
    ("objective.derivative=xyz", "objective.derivative='xyz': allowed: 'jvp' or 'dde'"),
    ("objective.dde_precision=bf16", "objective.dde_precision='bf16': allowed: 'fp32' or 'inherit'"),
])
def test_a_bad_value_is_one_line_naming_key_value_and_what_is_allowed(setting, message):
    with pytest.raises(UserError) as exc:
        resolve("omp-dde", "metaworld-reach", 0, "smoke", parse_set([setting]))
    assert message in str(exc.value) and len(str(exc.value).splitlines()) == 1


def test_every_bad_value_of_the_sections_is_reported_at_once():
    """The sections are checked before the objective (whose module imports torch): their errors come together."""
    with pytest.raises(UserError) as exc:
        resolve("omp-dde", "metaworld-reach", 0, "smoke",
                parse_set(["train.batch_size=0", "eval.episodes=0", "objective.epsilon=0"]))
    assert str(exc.value).splitlines() == ["train.batch_size=0: must be >= 1", "eval.episodes=0: must be >= 1"]
    with pytest.raises(UserError, match="^objective.epsilon=0: must be > 0$"):
        resolve("omp-dde", "metaworld-reach", 0, "smoke", parse_set(["objective.epsilon=0"]))


@pytest.mark.parametrize("method, setting, message", [
    ("dp3", "objective.inference_steps=200", "objective.inference_steps=200 must be <= "
                                             "objective.num_train_timesteps=100"),
    ("dp3", "objective.timestep_spacing=middle", "objective.timestep_spacing='middle': allowed:"),
    ("flowpolicy", "objective.eps=1", "objective.eps=1: must be < 1"),
    ("flowpolicy", "objective.num_segments=0", "objective.num_segments=0: must be >= 1"),
    ("mp1", "objective.sample_steps=0", "objective.sample_steps=0: must be >= 1"),
])
def test_the_baselines_settings_are_typed_and_bounded(method, setting, message):
    with pytest.raises(UserError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        resolve(method, "metaworld-reach", 0, "smoke", parse_set([setting]))


def test_mp1_jvp_under_torch_compile_is_refused_in_one_line():
    """Fails on the code before the rule: resolve accepted it, and the run failed at its first step deep inside
    aot_autograd ("does not currently support double backward"). The other JVP forms compile."""
    for method in ("mp1", "omp-jvp"):
        with pytest.raises(UserError, match="^objective.jvp_mode=mp1 cannot run with train.compile=true") as exc:
            resolve(method, "metaworld-reach", 0, "smoke", parse_set(["train.compile=true", "objective.jvp_mode=mp1"]))
        assert len(str(exc.value).splitlines()) == 1
    resolve("omp-jvp", "metaworld-reach", 0, "smoke", parse_set(["train.compile=true"]))  # forward: fine
    resolve("omp-dde", "metaworld-reach", 0, "smoke", parse_set(["train.compile=true", "objective.jvp_mode=mp1"]))


def test_an_exponent_without_a_dot_is_a_number_not_a_string():
    """YAML 1.1 reads 1e-4 as a string; --set train.lr=1e-4 is what people type."""
    assert parse_set(["train.lr=1e-4", "train.weight_decay=-2.5E+3"]) == {"train": {"lr": 1e-4,
                                                                                    "weight_decay": -2500.0}}
    assert parse_set(["data.dataset=1e4x"]) == {"data": {"dataset": "1e4x"}}


def test_an_adroit_rule_is_fine_on_adroit_and_grad_clip_may_be_off():
    cfg = resolve("omp-dde", "adroit-door", 0, "smoke", parse_set(["env.success_rule=end", "train.grad_clip=null"]))
    assert cfg.env.success_rule == "end" and cfg.train.grad_clip is None


def test_train_threads_left_to_the_cores_hashes_as_the_one_thread_every_earlier_run_had():
    """train.threads None (the cores the run is given) keeps the pinned hashes above: a sweep still finds its runs;
    an explicit count is still part of a run's identity, as it always was."""
    default = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke")
    assert default.train.threads is None
    one = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", {"train": {"threads": 1}})
    two = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", {"train": {"threads": 2}})
    assert default.config_hash() == one.config_hash() != two.config_hash()


def test_a_task_is_a_datasets_label_only_without_evaluation_and_with_a_dataset():
    """A dataset without a simulator names its runs' task (docs/data.md); any other unknown task stays the
    unknown-task error, and so does a label that looks like a simulator task (it would train adroit's epochs)."""
    nosim = {"data": {"dataset": "robot.zarr"}, "eval": {"enabled": False}}
    cfg = resolve("omp-dde", "my-arm", 0, "smoke", nosim)
    assert (cfg.task, cfg.without_simulator, cfg.epochs, cfg.env.episode_length) == ("my-arm", True, 2, 100)
    evaluated = resolve("omp-dde", "metaworld-reach", 0, "smoke")
    assert not evaluated.without_simulator
    assert resolve("omp-dde", "metaworld-reach", 0, "smoke", {"eval": {"enabled": False}}).config_hash() \
        != evaluated.config_hash()  # eval.enabled false is in the hash (true, every earlier run's, is not)
    for task, overrides in (("my-arm", {"eval": {"enabled": False}}), ("my-arm", {"data": nosim["data"]}),
                            ("adroit-arm", nosim)):
        with pytest.raises(UserError, match=f"unknown task '{task}'"):
            resolve("omp-dde", task, 0, "smoke", overrides)


def test_an_unknown_key_is_named_once_with_its_section():
    """The message said the key twice ("unknown config key 'train.nope' 'nope'")."""
    with pytest.raises(UserError) as err:
        resolve("omp-dde", "metaworld-reach", 0, profile="smoke", overrides={"train": {"nope": 1}})
    assert str(err.value).startswith("unknown config key 'train.nope'; allowed: ")
    assert str(err.value).count("nope") == 1
