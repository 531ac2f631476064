"""Typed run configuration: dataclasses, YAML profiles with unknown-key errors, and `--set section.key=value`.

A benchmark run is a pure function of one resolved `RunConfig`. Resolution order (later wins):
dataclass defaults (the paper's protocol) < the method's defaults < the protocol profile < `--set` overrides.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

from omp_bench.core.errors import UserError, unknown

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SUITES_DIR = PROJECT_ROOT / "suites"
PROFILES_DIR = SUITES_DIR / "profiles"


@dataclass
class HorizonConfig:
    horizon: int = 4  # predicted action chunk length
    n_obs_steps: int = 2  # observation window
    n_action_steps: int = 3  # executed actions, taken from index n_obs_steps-1 of the chunk


@dataclass
class NetworkConfig:
    # ConditionalUnet1D (DP3 sizes by default: about 255 M parameters)
    down_dims: list[int] = field(default_factory=lambda: [512, 1024, 2048])
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    blocks_per_stage: int = 2
    mid_blocks: int = 2
    # conv implementation: "torch" (nn.Conv1d), "unfold" (pad+unfold+matmul), "auto" (unfold on CPU, torch on CUDA)
    conv_impl: str = "auto"
    # DP3 encoder
    pointnet_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    pointcloud_feature_dim: int = 64
    state_mlp_dims: list[int] = field(default_factory=lambda: [64, 64])
    use_pc_color: bool = False


@dataclass
class EnvConfig:
    episode_length: int = 200
    points: int = 512  # points fed to the policy at evaluation (demos are stored with data.points_stored)
    image_size: int | None = None  # None: the family's default (Meta-World 128, Adroit 84)
    # Meta-World: "any" = success at any step; "reference" = only the last 2 of every 3 executed steps are checked
    # Adroit: "end" = goal achieved at the end (mean of the last two flags, the references); "any" = any step
    success_rule: str | None = None
    action_repeat: int | None = None  # None: family default (Adroit references: 2; Meta-World 1)
    # Meta-World point-cloud frame: "reference" (the references' camera-based frame and crop, so their datasets and
    # ours match) or "world" (table top at z = 0, a world-frame crop)
    pc_frame: str = "reference"


@dataclass
class DataConfig:
    demos: int = 10
    points_stored: int = 1024
    min_success_steps: int | None = None  # None: family default (Meta-World 5, Adroit 10)
    holdout_validation: bool = False  # references hold out 2% (>= 1 episode): "10 demos" trained on 9
    dataset: str | None = None  # a dataset in the reference zarr layout instead of the cached demos
    demo_seed: int = 0  # seed of the first demo episode (episodes use demo_seed, demo_seed+1, ...)


@dataclass
class TrainConfig:
    epochs: int = 1000  # Meta-World
    epochs_adroit: int = 3000
    steps_per_epoch: int | None = None  # None: one pass over the dataset (the references' epoch)
    batch_size: int = 128
    lr: float = 1e-4
    betas: list[float] = field(default_factory=lambda: [0.95, 0.999])
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    grad_clip: float = 1.0
    ema_power: float = 0.75
    ema_max: float = 0.9999
    eval_every: int = 200  # epochs; also at epoch 0
    checkpoint_every: int | None = None  # epochs; None: at every evaluation
    train_points: int | None = None  # points per training cloud (a prefix of the stored FPS order); None: all
    threads: int = 1  # torch threads in the training process
    device: str = "auto"  # auto: cuda when available, else cpu
    log_every: int = 50  # steps between train.jsonl lines


@dataclass
class EvalConfig:
    episodes: int = 20
    # episode i of an evaluation uses seed seed_base + 1000 * run_seed + i: disjoint from demo seeds
    seed_base: int = 1_000_000


@dataclass
class RunConfig:
    method: str = "omp-dde"
    task: str = "metaworld-reach"
    seed: int = 0
    profile: str = "paper"
    horizon: HorizonConfig = field(default_factory=HorizonConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    objective: dict[str, Any] = field(default_factory=dict)  # the method's settings, validated by its objective

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def config_hash(self) -> str:
        """Identity of a run: changes whenever any setting that can change its result changes."""
        return hash_of(self.to_dict())

    @property
    def family(self) -> str:
        return self.task.split("-", 1)[0]

    @property
    def epochs(self) -> int:
        return self.train.epochs_adroit if self.family == "adroit" else self.train.epochs


def hash_of(config_dict: dict) -> str:
    """RunConfig.config_hash of a config's to_dict() (a sweep hashes hundreds of dicts without rebuilding them)."""
    blob = json.dumps(config_dict, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _merge_into(obj: Any, updates: dict, where: str) -> None:
    """Set dataclass fields from a nested dict, refusing unknown keys (with the allowed ones named)."""
    names = {f.name for f in fields(obj)}
    for key, value in updates.items():
        if key not in names:
            raise unknown(f"config key '{where}{key}'", key, names)
        current = getattr(obj, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise UserError(f"config key '{where}{key}' is a section; give it a mapping, not {value!r}")
            _merge_into(current, value, f"{where}{key}.")
        elif key == "objective":
            if not isinstance(value, dict):
                raise UserError(f"config key 'objective' must be a mapping, not {value!r}")
            current.update(value)
        else:
            setattr(obj, key, value)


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


def yaml_names(folder: Path) -> list[str]:
    return sorted(p.stem for p in Path(folder).glob("*.yaml"))


def load_named_yaml(folder: Path, kind: str, name: str) -> dict:
    """folder/<name>.yaml, or the one-line 'unknown <kind>' error listing the names that exist."""
    path = Path(folder) / f"{name}.yaml"
    if not path.exists():
        raise unknown(kind, name, yaml_names(folder))
    return load_yaml(path)


def available_profiles() -> list[str]:
    return yaml_names(PROFILES_DIR)


def load_profile(name: str) -> dict:
    data = load_named_yaml(PROFILES_DIR, "profile", name)
    data.pop("description", None)
    return data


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
    """Build the full run config and validate every name in it (method, task, objective settings)."""
    from omp_bench.methods import registry as methods# late: keeps config importable without torch
    from omp_bench.envs import tasks

    spec = methods.get(method)
    tasks.get(task)
    cfg = RunConfig(method=method, task=task, seed=int(seed), profile=profile)
    _merge_into(cfg, spec.defaults, "")
    _merge_into(cfg, load_profile(profile), "")
    if overrides:
        _merge_into(cfg, overrides, "")
    cfg.objective = spec.objective_settings(cfg.objective)  # fills defaults, refuses unknown keys
    return cfg


def from_dict(data: dict) -> RunConfig:
    cfg = RunConfig()
    _merge_into(cfg, data, "")
    return cfg
