"""Typed run configuration: dataclasses, YAML profiles with unknown-key errors, and `--set section.key=value`.

A benchmark run is a pure function of one resolved `RunConfig`. Resolution order (later wins):
dataclass defaults (the paper's protocol) < the method's defaults < the protocol profile < `--set` overrides.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import field, fields, is_dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from omp_bench.core import resources
from omp_bench.core.errors import UserError, unknown
from omp_bench.core.validation import (Count, CountOrAuto, Flag, NonNegative, NonNegativeInt, Positive, Probability,
                                       Real, Text, build, choice)

Device = choice(r"auto|cpu|mps|cuda(:\d+)?", "auto, cpu, mps, cuda, cuda:N")
SUCCESS_RULES = {"metaworld": ("any", "reference"), "adroit": ("end", "any"), "gym": ("any", "end")}
EXPERT_REF = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")


@dataclass
class HorizonConfig:
    horizon: Count = 4  # predicted action chunk length
    n_obs_steps: Count = 2  # observation window
    n_action_steps: Count = 3  # executed actions, taken from index n_obs_steps-1 of the chunk

    @model_validator(mode="after")
    def _chunk_holds_the_executed_actions(self):
        need = self.n_obs_steps - 1 + self.n_action_steps
        if self.horizon < need:
            raise ValueError(f"horizon.horizon={self.horizon} must be >= n_obs_steps - 1 + n_action_steps = {need}")
        return self


@dataclass
class NetworkConfig:
    # ConditionalUnet1D (DP3 sizes by default: about 255 M parameters)
    down_dims: Annotated[list[Count], Field(min_length=1)] = field(default_factory=lambda: [512, 1024, 2048])
    kernel_size: Count = 5
    n_groups: Count = 8
    step_embed_dim: Annotated[int, Field(ge=4)] = 128
    blocks_per_stage: Count = 2
    mid_blocks: NonNegativeInt = 2
    # conv implementation: "torch" (nn.Conv1d), "unfold" (pad+unfold+matmul), "auto" (unfold on CPU, torch on CUDA)
    conv_impl: Literal["torch", "unfold", "auto"] = "auto"
    # DP3 encoder
    pointnet_dims: Annotated[list[Count], Field(min_length=1)] = field(default_factory=lambda: [64, 128, 256])
    pointcloud_feature_dim: Count = 64
    state_mlp_dims: Annotated[list[Count], Field(min_length=1)] = field(default_factory=lambda: [64, 64])
    use_pc_color: Flag = False
    # the PointNet's weight gradients from every point, or from the points the max-pool picked (the others get
    # none): auto = pooled-points on the CPU, all-points on CUDA (model/pointnet.py). The same gradients to rounding
    pointnet_backward: Literal["auto", "all-points", "pooled-points"] = "auto"

    @property
    def pc_channels(self) -> int:
        """The point-cloud channels the encoder reads: xyz, or xyz+rgb with use_pc_color."""
        return 6 if self.use_pc_color else 3

    @model_validator(mode="after")
    def _unet_builds(self):
        if self.kernel_size % 2 == 0:  # 'same' padding of k // 2 keeps the chunk length only for odd kernels
            raise ValueError(f"network.kernel_size={self.kernel_size} must be odd")
        if self.step_embed_dim % 2:
            raise ValueError(f"network.step_embed_dim={self.step_embed_dim} must be even (sin and cos halves)")
        uneven = [d for d in self.down_dims if d % self.n_groups]
        if uneven:  # GroupNorm splits every stage's channels into n_groups
            raise ValueError(f"network.down_dims={self.down_dims} must all be multiples of "
                             f"network.n_groups={self.n_groups} (not {uneven[0]})")
        return self


@dataclass
class EnvConfig:
    # simulator steps per episode; None: the task's reference length (pen 100 as pen-v0 had, every other task 200)
    episode_length: Count | None = None
    points: Count = 512  # points fed to the policy at evaluation (demos are stored with data.points_stored)
    image_size: Count | None = None  # None: the family's default (Meta-World 128, Adroit 84)
    # Meta-World: "any" = success at any step; "reference" = only the last n_obs_steps flags of every executed chunk
    # of n_action_steps are checked (the references' multi-step wrapper)
    # Adroit: "end" = goal achieved at the end (mean of the last two flags, the references); "any" = any step
    # plugin tasks (gym:...): "any" = success at any step (default); "end" = the last step's info["success"]
    success_rule: Literal["any", "reference", "end"] | None = None
    action_repeat: Count | None = None  # None: family default (Adroit references: 2; Meta-World 1)
    # Meta-World point-cloud frame: "reference" (the references' camera-based frame and crop, so their datasets and
    # ours match) or "world" (table top at z = 0, a world-frame crop)
    pc_frame: Literal["reference", "world"] = "reference"


@dataclass
class DataConfig:
    demos: Count = 10
    points_stored: Count | None = None  # None: the family's reference count (Meta-World 1024, Adroit 512)
    min_success_steps: Count | None = None  # None: family default (Meta-World 5, Adroit 10)
    holdout_validation: Flag = False  # references hold out 2% (>= 1 episode): "10 demos" trained on 9
    dataset: Text | None = None  # a dataset in the reference zarr layout instead of the cached demos
    # module:function, observation dict -> action: the expert whose episodes are the demos, in place of the task's
    # scripted one (a plugin task has none); None: the scripted expert
    expert: Text | None = None
    demo_seed: NonNegativeInt = 0  # seed of the first demo episode (episodes use demo_seed, demo_seed+1, ...)


@dataclass
class TrainConfig:
    epochs: Count = 1000  # Meta-World
    epochs_adroit: Count = 3000
    steps_per_epoch: Count | None = None  # None: one pass over the dataset (the references' epoch)
    # the partial last batch of a pass (N not a multiple of batch_size): false = kept, ceil(N / batch) steps an
    # epoch, as DP3's, FlowPolicy's and MP1's DataLoader (no drop_last: torch's false) and their schedules count;
    # true = dropped, floor(N / batch) steps (omp-bench before the setting; the `quick` profile). No effect with
    # steps_per_epoch set (full batches drawn with replacement)
    drop_last: Flag = False
    batch_size: Count = 128
    lr: Positive = 1e-4
    betas: Annotated[list[Annotated[Real, Field(ge=0, lt=1)]], Field(min_length=2, max_length=2)] = \
        field(default_factory=lambda: [0.95, 0.999])
    weight_decay: NonNegative = 1e-6
    warmup_steps: NonNegativeInt = 500
    grad_clip: Positive | None = None  # max gradient norm; None: no clipping (no reference clips; the norm is logged)
    lr_schedule_epochs: Count | None = None  # epochs the cosine schedule spans; None: the run's (MP1's code: 3000)
    tf32: Flag | None = None  # CUDA TF32 for matmul and cuDNN conv; None: torch's defaults (matmul fp32, conv tf32)
    ema_power: Positive = 0.75
    ema_max: Probability = 0.9999
    eval_every: Count = 200  # epochs; also at epoch 0
    checkpoint_every: Count | None = None  # epochs; None: at every evaluation
    train_points: Count | None = None  # points per training cloud (a prefix of the stored FPS order); None: all
    threads: Count | None = None  # torch threads in the training process; None: the cores it is given (core/cores)
    device: Device = "auto"  # auto: cuda when available, else cpu
    log_every: Count = 50  # steps between train.jsonl lines
    keep_top_k: NonNegativeInt = 5  # EMA checkpoints of the k best evaluations kept (checkpoints/top/); 0: none
    # the precision of the EMA policies a run keeps for later (the top-k, best.pt, the export): float16 halves them
    # (each weight rounded to 11 significant bits; a tensor float16 cannot hold stays float32); training, its
    # evaluations and latest.pt are float32 whatever this says (docs/protocol.md, "What a run keeps")
    kept_precision: Literal["float32", "float16", "bfloat16"] = "float16"
    # at the end of a run, latest.pt keeps the training state (weights, EMA, AdamW moments: 4x the weights) or
    # shrinks to the run's bookkeeping, the final EMA policy being the export (false: the run cannot be resumed
    # past its end, which no sweep does)
    keep_resume_state: Flag = False
    amp: Flag = False  # bf16 autocast of the forward passes (CUDA or CPU); off: float32 as the references train
    compile: Flag = False  # torch.compile of the UNet; off: eager, as the references run
    # how AdamW's update runs: fused (one kernel), foreach, or loop (one tensor at a time: torch's default on CPU,
    # as the references run there). The same update, float rounding apart
    optimizer_impl: Literal["fused", "foreach", "loop"] = "fused"


@dataclass
class EvalConfig:
    episodes: Count = 20
    # episode i of an evaluation uses seed seed_base + 1000 * run_seed + i: disjoint from demo seeds
    seed_base: NonNegativeInt = 1_000_000
    video_episodes: NonNegativeInt = 0  # the first k episodes of every evaluation as MP4 (RUN/videos/)
    # true: new recorded seeds at every evaluation, drawn from (seed_base, run seed, epoch), as the references draw
    # fresh initial states; false: the same seeds at every evaluation (the clean protocol)
    fresh_seeds: Flag = True
    # environment worker processes, the policy's calls overlapped with their steps (run/vector_eval.py); 1: the
    # environment in the run's own process; auto: one per core the run is given (core/cores.py). Per-episode
    # results equal one worker's exactly, so this is not in the config hash.
    workers: CountOrAuto = "auto"
    # false: the run is never evaluated (a dataset without a simulator, docs/data.md): no success rate, the task a
    # label naming its folder, the kept checkpoints the latest ones (docs/protocol.md, "Training without evaluation")
    enabled: Flag = True


@dataclass
class RunConfig:
    method: Text = "omp-dde"
    task: Text = "metaworld-reach"
    seed: NonNegativeInt = 0
    profile: Text = "paper"
    horizon: HorizonConfig = field(default_factory=HorizonConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    objective: dict[str, Any] = field(default_factory=dict)  # the method's settings, validated by its objective

    @model_validator(mode="after")
    def _sections_agree(self):
        self._fill_task_defaults()
        schedule = self.train.lr_schedule_epochs
        if schedule is not None and schedule < self.epochs:
            raise ValueError(f"train.lr_schedule_epochs={schedule} must be >= the run's {self.epochs} epochs "
                             f"(or null: the run's epochs)")
        stages = 2 ** (len(self.network.down_dims) - 1)  # the UNet halves the chunk once per stage but the last
        if self.horizon.horizon % stages:
            raise ValueError(f"horizon.horizon={self.horizon.horizon} must be a multiple of {stages} for "
                             f"{len(self.network.down_dims)} network.down_dims (the UNet halves it per stage)")
        points = self.train.train_points
        stored = self.data.points_stored
        if points is not None and self.data.dataset is None and stored is not None and points > stored:
            raise ValueError(f"train.train_points={points} must be <= data.points_stored={self.data.points_stored}")
        self._demos_have_a_source()
        rules = SUCCESS_RULES.get(self.family)
        if self.env.success_rule is not None and rules and self.env.success_rule not in rules:
            raise ValueError(f"env.success_rule={self.env.success_rule!r} is not a {self.family} rule; allowed: "
                             f"{', '.join(rules)}")
        return self

    def _demos_have_a_source(self) -> None:
        expert = self.data.expert
        if expert is not None and not EXPERT_REF.fullmatch(expert):
            raise ValueError(f"data.expert={expert!r} must name a function as module:function, e.g. "
                             f"mylab.experts:reach")
        if self.family != "gym":
            return
        if self.data.dataset is None and expert is None:
            raise ValueError(f"task {self.task} has no scripted expert: give its demos as --dataset PATH (DP3's zarr "
                             f"layout) or --set data.expert=module:function (observation dict -> action)")
        if self.eval.video_episodes:
            raise ValueError(f"eval.video_episodes={self.eval.video_episodes}: plugin task {self.task} records no "
                             f"videos; set it to 0")

    def _fill_task_defaults(self) -> None:
        """Settings left None mean the task's reference value; write it in, so the config (its hash, the demo cache
        key, `omp-bench config`) shows the number that runs."""
        from omp_bench.envs import tasks  # no simulator: names and reference values only

        spec = tasks.registry().get(self.task)
        if spec is None and self.family == "gym" and None in (self.env.episode_length, self.data.points_stored):
            spec = tasks.get(self.task)  # a plugin task's defaults are its environment's: built once, then cached
        if spec is None:  # an unknown task is resolve()'s one-line error, or a dataset's label (docs/data.md)
            return
        if self.env.episode_length is None:
            self.env.episode_length = spec.episode_length
        if self.data.points_stored is None:
            self.data.points_stored = spec.points_stored

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def config_hash(self) -> str:
        """Identity of a run: changes whenever any setting that can change its result changes."""
        return hash_of(self.to_dict())

    @property
    def without_simulator(self) -> bool:
        """A run of a dataset without a simulator: its task is the dataset's label (is_dataset_label)."""
        return is_dataset_label(self.task, {"eval": {"enabled": self.eval.enabled},
                                            "data": {"dataset": self.data.dataset}})

    @property
    def family(self) -> str:
        from omp_bench.envs import tasks

        return tasks.family_of(self.task)

    @property
    def epochs(self) -> int:
        return self.train.epochs_adroit if self.family == "adroit" else self.train.epochs


# Settings that change what a run keeps, or how fast it runs, never what it measures: outside the hash, so a run
# folder resumes with another value (and folders written before the setting existed keep their identity).
# eval.workers: parallel episodes equal one worker's (tests/envs/test_gymnasium_envs.py). train.optimizer_impl: the
# same AdamW and EMA update, equal to float rounding (tests/run/test_step.py). network.pointnet_backward: the same
# weight gradients, equal to float rounding (tests/model/test_pointnet.py).
NOT_HASHED = {"train": ("keep_top_k", "kept_precision", "keep_resume_state", "optimizer_impl"),
              "network": ("pointnet_backward",),
              "eval": ("video_episodes", "workers")}

# Settings added after run folders were written: (section, key) -> the value every earlier folder ran with.
# That value is left out of the hash, so an earlier folder keeps its recorded hash, and rundir.read_config_dict
# fills it into a config.yaml that lacks the key: the folder reads back, and resumes, as what it was.
# objective.dde_precision: every earlier OMP-DDE ran its difference passes at the step's precision (inherit).
# train.kept_precision, train.keep_resume_state: an earlier folder kept float32 policies and its whole latest.pt.
# data.expert: every earlier folder's demos came from its task's scripted expert (None).
# eval.enabled: every earlier run was evaluated.
SINCE_ADDED = {("train", "drop_last"): True, ("objective", "dde_precision"): "inherit",
               ("train", "kept_precision"): "float32", ("train", "keep_resume_state"): True,
               ("data", "expert"): None, ("eval", "enabled"): True}
# An objective setting exists only in the objectives that declare it: (section, key) -> a key its section then
# holds too (objective.derivative: MeanFlow's family, OMP and MP1; FlowPolicy's and DP3's settings have neither).
SINCE_ADDED_BESIDE = {("objective", "dde_precision"): "derivative"}


def since_added_applies(section: str, key: str, values: dict) -> bool:
    """Whether the SINCE_ADDED setting (section, key) belongs in a stored section holding `values`."""
    beside = SINCE_ADDED_BESIDE.get((section, key))
    return beside is None or beside in values


def _unmeasured(config_dict: dict) -> dict[str, set]:
    """section -> the keys left out of the hash: NOT_HASHED, a SINCE_ADDED setting at its earlier value,
    train.drop_last where steps_per_epoch is set (no pass, so no last batch), and objective.dde_precision where
    du/dt is not a difference (a JVP: the setting acts on nothing, so OMP-JVP's and MP1's hashes stay)."""
    out = {section: set(keys) for section, keys in NOT_HASHED.items()}
    for (section, key), earlier in SINCE_ADDED.items():
        values = config_dict.get(section)
        if isinstance(values, dict) and values.get(key, earlier) == earlier:
            out.setdefault(section, set()).add(key)
    train = config_dict.get("train")
    if isinstance(train, dict) and train.get("steps_per_epoch") is not None:
        out.setdefault("train", set()).add("drop_last")
    objective = config_dict.get("objective")
    if isinstance(objective, dict) and objective.get("derivative") != "dde":
        out.setdefault("objective", set()).add("dde_precision")
    return out


# Settings whose value changes how fast a run goes, not what it measures, but that were hashed from the start:
# (section, key) -> (the new default, the value it hashes as). train.threads None (the cores the run is given,
# core/cores.py) hashes as 1, what every run had before, so a sweep still finds the runs it already did.
HASHED_AS = {("train", "threads"): (None, 1)}


def _hashed_values(config_dict: dict) -> dict:
    out = dict(config_dict)
    for (section, key), (value, hashed) in HASHED_AS.items():
        values = out.get(section)
        if isinstance(values, dict) and key in values and values[key] == value:
            out[section] = {**values, key: hashed}
    return out


def hash_of(config_dict: dict) -> str:
    """RunConfig.config_hash of a config's to_dict() (a sweep hashes hundreds of dicts without rebuilding them)."""
    config_dict = _hashed_values(config_dict)
    left_out = _unmeasured(config_dict)
    config_dict = {k: ({kk: vv for kk, vv in v.items() if kk not in left_out[k]} if k in left_out
                       and isinstance(v, dict) else v) for k, v in config_dict.items()}
    blob = json.dumps(config_dict, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def check_keys(updates: dict, cls: type = None, where: str = "") -> None:
    """Refuse unknown keys (naming the allowed ones) and a value where a section belongs; values are typed and
    bounded by pydantic when the config is built."""
    cls = cls or RunConfig
    section = {f.name: f.type for f in fields(cls)}
    sections = {f.name: f.default_factory for f in fields(cls) if is_dataclass(f.default_factory)}
    for key, value in updates.items():
        if key not in section:
            raise unknown("config key", f"{where}{key}", section)
        if key in sections or key == "objective":
            if not isinstance(value, dict):
                raise UserError(f"config key '{where}{key}' is a section; give it a mapping, not {value!r}")
            if key in sections:
                check_keys(value, sections[key], f"{where}{key}.")


def load_yaml(path: Path) -> dict:
    if not path.exists():
        raise UserError(f"missing file: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise UserError(f"malformed YAML in {path}: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path} must hold a mapping at its top level")
    return data


def load_named_yaml(kind: str, name: str) -> dict:
    """The suite, profile or grid file of that name or path (`resources.find`), or the one-line 'unknown <kind>'
    error listing the names that exist."""
    return load_yaml(resources.find(kind, name))


def available_profiles() -> list[str]:
    return resources.names("profile")


def load_profile(name: str, _seen: tuple[str, ...] = ()) -> dict:
    """A protocol profile by name (suites/profiles/<name>.yaml) or by the path of a YAML file. `extends: <profile>`
    starts from another profile, so a protocol that differs from the paper's in a few settings says only those."""
    if name in _seen:
        raise UserError(f"profile {name!r} extends itself through {' -> '.join(_seen + (name,))}")
    data = load_named_yaml("profile", name)
    data.pop("description", None)
    base = data.pop("extends", None)
    return deep_update(load_profile(str(base), _seen + (name,)), data) if base else data


_EXPONENT_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def parse_set(items: list[str] | None) -> dict:
    """`["train.epochs=5", "objective.lambda_da=0"]` -> nested dict; values parsed as YAML scalars/lists."""
    out: dict = {}
    for item in items or []:
        if "=" not in item or item.startswith("="):
            raise UserError(f"malformed --set {item!r}: expected section.key=value, e.g. train.epochs=5")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if any(not p for p in parts):
            raise UserError(f"malformed --set {item!r}: empty key part in {key!r}")
        try:
            value = yaml.safe_load(raw) if raw != "" else None
        except yaml.YAMLError:
            raise UserError(f"malformed --set {item!r}: value {raw!r} is not valid YAML") from None
        if isinstance(value, str) and _EXPONENT_FLOAT.match(value):  # YAML 1.1 reads 1e-4 as a string
            value = float(value)
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise UserError(f"malformed --set {item!r}: {p!r} is set both as a value and a section")
        node[parts[-1]] = value
    return out


def deep_update(base: dict, updates: dict) -> dict:
    out = dict(base)
    for k, v in updates.items():
        out[k] = deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def resolve(method: str, task: str, seed: int, profile: str = "paper", overrides: dict | None = None) -> RunConfig:
    """Build the full run config and validate all of it (names, types, bounds, cross-field rules, the objective's
    settings) before anything is written: every bad value is one line of the UserError."""
    from omp_bench.methods import registry as methods  # late: keeps config importable without torch
    from omp_bench.envs import tasks

    spec = methods.get(method)
    values: dict = {"method": method, "task": task, "seed": seed, "profile": profile}
    for layer in (spec.defaults, load_profile(profile), overrides or {}):
        check_keys(layer)
        values = deep_update(values, layer)
    if not is_dataset_label(task, values):
        tasks.get(task)
    cfg = build(RunConfig, values)  # first, and without torch: a bad section value is refused in a blink
    if cfg.data.expert is not None:  # importable and callable, or refused before any run starts
        from omp_bench.core.imports import load_function

        load_function(cfg.data.expert, f"data.expert={cfg.data.expert!r}")
    cfg.objective = spec.objective_settings(cfg.objective)  # fills defaults; imports the objective (and torch)
    if cfg.train.compile and cfg.objective.get("derivative") == "jvp" and cfg.objective.get("jvp_mode") == "mp1":
        raise UserError("objective.jvp_mode=mp1 cannot run with train.compile=true (MP1's JVP is a double backward, "
                        "which torch.compile's aot_autograd does not support); use jvp_mode forward or "
                        "forward-nograd, or train.compile=false")
    return cfg


_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=-]*$")  # a folder name that needs no quoting in a shell


def is_dataset_label(task: str, values: dict) -> bool:
    """Whether `task` names the runs of a dataset trained without a simulator (data.dataset given, eval.enabled
    false) rather than a simulator task: any plain folder name that is not a task and not of a simulator family
    (`adroit-x` would train for train.epochs_adroit, `gym:...` is a plugin task: theirs is the task's own error).
    Refused in one line when it would make a bad folder name."""
    from omp_bench.envs import gym_tasks, tasks
    from omp_bench.envs.task_spec import FAMILY_POINTS_STORED

    simulator = task in tasks.registry() or tasks.family_of(task) in (*FAMILY_POINTS_STORED, gym_tasks.FAMILY)
    if simulator or values.get("eval", {}).get("enabled", True) or not values.get("data", {}).get("dataset"):
        return False
    if not _LABEL.match(task):
        raise UserError(f"task label {task!r} of dataset {values['data']['dataset']} is not a plain folder name "
                        f"(letters, digits, . _ + = -; not starting with one of . _ + = -)")
    return True


def from_dict(data: dict) -> RunConfig:
    check_keys(data)
    return build(RunConfig, data)
