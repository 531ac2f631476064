"""The one Policy: DP3's point-cloud encoder + a ConditionalUnet1D, trained and sampled by an Objective.

The trainer, evaluator and profilers use only this interface: compute_loss(batch), predict_action(obs), reset(),
nfe, and `export` / `load_policy` of weights + config. They never branch on the method.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from omp_bench.model.conv import resolve_conv_impl
from omp_bench.model.normalizer import LimitsNormalizer
from omp_bench.model.pointnet import DP3Encoder
from omp_bench.model.unet1d import ConditionalUnet1D


class Policy(nn.Module):
    def __init__(self, objective, action_dim: int, state_dim: int, horizon_cfg, net_cfg, device="cpu"):
        super().__init__()
        self.objective = objective
        self.horizon = horizon_cfg.horizon
        self.n_obs_steps = horizon_cfg.n_obs_steps
        self.n_action_steps = horizon_cfg.n_action_steps
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps} "
                             f"exceeds horizon {self.horizon}")
        self.action_dim = action_dim
        self.encoder = DP3Encoder(state_dim, net_cfg.pointnet_dims, net_cfg.pointcloud_feature_dim,
                                  net_cfg.state_mlp_dims, net_cfg.use_pc_color, net_cfg.pointnet_backward)
        self.unet = ConditionalUnet1D(action_dim, self.encoder.out_dim * self.n_obs_steps, net_cfg.down_dims,
                                      net_cfg.kernel_size, net_cfg.n_groups, net_cfg.step_embed_dim,
                                      net_cfg.blocks_per_stage, net_cfg.mid_blocks,
                                      use_r_embedding=objective.uses_r,
                                      conv_impl=resolve_conv_impl(net_cfg.conv_impl, device))
        pc_dim = net_cfg.pc_channels
        self.norm = nn.ModuleDict({"action": LimitsNormalizer(action_dim), "agent_pos": LimitsNormalizer(state_dim),
                                   "point_cloud": LimitsNormalizer(pc_dim)})
        self.pc_dim = pc_dim

    @property
    def nfe(self) -> int:
        return self.objective.nfe

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def fit_normalizers(self, action: torch.Tensor, agent_pos: torch.Tensor, point_cloud: torch.Tensor) -> None:
        self.norm["action"].fit(action)
        self.norm["agent_pos"].fit(agent_pos)
        self.norm["point_cloud"].fit(point_cloud[..., : self.pc_dim])

    def encode(self, obs: dict) -> torch.Tensor:
        """obs: point_cloud (B, To, P, C), agent_pos (B, To, D) -> global condition (B, To * F)."""
        pc = self.norm["point_cloud"].normalize(obs["point_cloud"][..., : self.pc_dim])
        pos = self.norm["agent_pos"].normalize(obs["agent_pos"])
        b, to = pos.shape[:2]
        feats = self.encoder(pc.flatten(0, 1), pos.flatten(0, 1))
        return feats.reshape(b, to * feats.shape[-1])

    def compute_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        cond = self.encode(batch["obs"])
        x = self.norm["action"].normalize(batch["action"])
        return self.objective.loss(self.unet, x, cond)

    def compile_unet(self) -> None:
        """torch.compile the UNet in place (nn.Module.compile: the state-dict keys stay those of the eager UNet, so
        checkpoints load either way)."""
        self.unet.compile()

    @torch.no_grad()
    def predict_action(self, obs: dict, generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> dict:
        """obs window -> {'action': the n_action_steps to execute (B, Na, A), 'action_pred': the chunk}.
        `noise` (B, T, A): the sampler's starting noise, e.g. each sample's from its own episode's generator."""
        cond = self.encode(obs)
        b = cond.shape[0]
        if noise is None:
            noise = torch.randn(b, self.horizon, self.action_dim, device=cond.device, generator=generator)
        chunk = self.norm["action"].unnormalize(self.objective.sample(self.unet, noise, cond))
        start = self.n_obs_steps - 1
        return {"action": chunk[:, start:start + self.n_action_steps], "action_pred": chunk}

    def reset(self) -> None:
        """The policy is stateless between calls; the evaluator keeps the observation window."""

    # -- persistence -------------------------------------------------------------------------------------------
    def export(self, path: Path, config: dict, state: dict | None = None) -> None:
        """Weights (safetensors, no pickle) + the resolved config, enough to rebuild with `load_policy`; `state`:
        the weights to write instead of the module's own (run/keep.py's, at train.kept_precision). The folder is
        written beside its place and swapped in whole: a reader never sees the weights of one export and the
        config of another, and a kill leaves the previous export."""
        from safetensors.torch import save

        from omp_bench.core import rundir
        from omp_bench.core.store import atomic_write_bytes, atomic_write_yaml, replacing_dir

        state = self.state_dict() if state is None else state
        with replacing_dir(Path(path)) as tmp:  # serialised in memory: a full disk is one line, no side folder left
            atomic_write_bytes(tmp / rundir.EXPORT_WEIGHTS, save({k: v.contiguous() for k, v in state.items()}))
            atomic_write_yaml(tmp / rundir.CONFIG, config)


def build_policy(cfg, action_dim: int, state_dim: int, device) -> Policy:
    from omp_bench.methods import registry as methods

    objective = methods.get(cfg.method).build(cfg.objective)
    return Policy(objective, action_dim, state_dim, cfg.horizon, cfg.network, device).to(device)


def load_policy(export_dir: Path, device: str = "cpu") -> Policy:
    """The policy a run exported (RUN/export: model.safetensors + config.yaml), rebuilt for any method and ready to
    act: `from omp_bench import load_policy; policy = load_policy(run_dir / "export")`. The normalisers' statistics
    are in the weights, and their sizes give the action and state dimensions, so no dataset is needed; `.config`
    holds the run's resolved settings. examples/deploy.py runs one on an environment."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from omp_bench.core import rundir
    from omp_bench.core.config import from_dict
    from omp_bench.core.errors import UserError
    from omp_bench.core.store import load_yaml_safe

    export_dir = Path(export_dir)
    weights, config = export_dir / rundir.EXPORT_WEIGHTS, export_dir / rundir.CONFIG
    for path in (weights, config):
        if not path.exists():
            raise UserError(f"not a policy export (no {path.name}): {export_dir}")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as exc:
        raise UserError(f"corrupt {weights}: {str(exc).splitlines()[0][:200]}") from None
    cfg = from_dict(rundir.stored_config(load_yaml_safe(config)))  # an export written by an earlier version too
    policy = build_policy(cfg, state["norm.action.scale"].shape[0], state["norm.agent_pos.scale"].shape[0], device)
    policy.load_state_dict(state)
    policy.config = cfg  # the run's resolved settings (its task, env.points, ...): what a deployment loop reads
    return policy.eval()
