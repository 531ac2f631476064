"""A policy's sampler as an ONNX graph: `omp-bench export --onnx RUN` writes RUN/export/policy.onnx and onnx.json.

The graph is the whole of `Policy.predict_action`: the normalisers, the point-cloud encoder, the objective's sampler
(one UNet forward for OMP-JVP, OMP-DDE, MP1 and FlowPolicy; DP3's 10 DDIM steps unrolled) and the unnormalised
chunk. The starting noise is an input, so the graph is deterministic and its output can be compared with torch's
for the same noise:

    inputs   point_cloud (B, n_obs_steps, P, C) float32, agent_pos (B, n_obs_steps, D), noise (B, horizon, A)
    outputs  action (B, n_action_steps, A): the actions to execute; action_pred (B, horizon, A): the whole chunk

B and P are dynamic. Every export is checked before it is written: onnxruntime against the torch policy on real
observation windows from the run's dataset, to TOLERANCE (the largest difference is printed and kept in onnx.json).

The exporter is torch's TorchScript-based one (`torch.onnx.export(..., dynamo=False)`): on torch 2.13 the
torch.export-based exporter (dynamo=True, with onnxscript) took about 13x longer on the smoke network (67 against
5 s) and could not export DP3 (diffusers' DDIM step indexes with a data-dependent timestep).
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from omp_bench.core.errors import UserError

TOLERANCE = 1e-4  # the largest |onnxruntime - torch| allowed on an action, in the action's own units
OPSET = 17
INPUTS = ("point_cloud", "agent_pos", "noise")
OUTPUTS = ("action", "action_pred")
CHECK_WINDOWS = 16  # observation windows of the run's dataset the check runs on
INSTALL_HINT = "pip install 'omp-bench[onnx]'"


def require_onnx():
    """onnxruntime (and onnx, which torch's exporter needs), or a one-line error saying how to install them."""
    try:
        import onnx  # noqa: F401
        import onnxruntime
    except ImportError as exc:
        raise UserError(f"ONNX export needs onnx and onnxruntime ({exc.name} is missing): {INSTALL_HINT}") from None
    return onnxruntime


class ActionSampler(nn.Module):
    """predict_action with the noise an input and plain tensors in and out: the module the exporter traces."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, point_cloud, agent_pos, noise):
        out = self.policy.predict_action({"point_cloud": point_cloud, "agent_pos": agent_pos}, noise=noise)
        return out["action"], out["action_pred"]


def with_torch_convolutions(policy, cfg):
    """The same policy (same objective, same weights) with nn.Conv1d convolutions: they export as ONNX Conv nodes,
    where the CPU's unfold form (network.conv_impl auto) would export as slices, concatenations and matmuls."""
    from omp_bench.model.policy import Policy

    twin = Policy(policy.objective, policy.action_dim, policy.norm["agent_pos"].scale.shape[0], cfg.horizon,
                  dataclasses.replace(cfg.network, conv_impl="torch"))
    twin.load_state_dict(policy.state_dict())
    return twin.eval()


def to_onnx(policy, cfg, example: dict) -> bytes:
    """The serialised ONNX graph of `policy`'s sampler, traced on `example` (a window dict of a batch of 2 or more:
    at batch 1 the trace would fix the UNet's time-embedding broadcast to one sample)."""
    require_onnx()
    sampler = ActionSampler(with_torch_convolutions(policy, cfg).cpu())
    obs = {k: example[k].detach().float().cpu() for k in ("point_cloud", "agent_pos")}
    noise = torch.zeros(obs["agent_pos"].shape[0], policy.horizon, policy.action_dim)
    dynamic = {"point_cloud": {0: "batch", 2: "points"}, "agent_pos": {0: "batch"}, "noise": {0: "batch"},
               "action": {0: "batch"}, "action_pred": {0: "batch"}}
    buffer = io.BytesIO()
    # the tracer's warnings are notes on shapes read as Python values (static in this graph); a failing export
    # logs its whole graph to the process's stdout from C++ (torch 2.13 leaves that log on), not for a user's eyes
    with warnings.catch_warnings(), _stdout_discarded():
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(sampler, (obs["point_cloud"], obs["agent_pos"], noise), buffer, dynamo=False,
                              input_names=list(INPUTS), output_names=list(OUTPUTS), dynamic_axes=dynamic,
                              opset_version=OPSET)
        except Exception as exc:  # an operator ONNX lacks (a plugin method's sampler), a graph over protobuf's 2 GB
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
            raise UserError(f"method {cfg.method}: its sampler does not export to ONNX (opset {OPSET}): "
                            f"{first}") from None
    return buffer.getvalue()


@contextlib.contextmanager
def _stdout_discarded():
    """File descriptor 1 sent to /dev/null for the block (what C++ writes there too), then given back."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def session(model: bytes | Path, threads: int = 1):
    """An onnxruntime CPU session of a graph (its bytes or its file), on `threads` intra-op threads."""
    ort = require_onnx()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    source = str(model) if isinstance(model, Path) else model
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])


def run_session(sess, obs: dict, noise) -> dict[str, np.ndarray]:
    """{action, action_pred} from a session for an observation window and noise (numpy arrays or CPU tensors)."""
    feed = {"point_cloud": obs["point_cloud"], "agent_pos": obs["agent_pos"], "noise": noise}
    feed = {k: np.ascontiguousarray(v.numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float32)
            for k, v in feed.items()}
    return dict(zip(OUTPUTS, sess.run(list(OUTPUTS), feed)))


def max_error(policy, sess, obs: dict, noise: torch.Tensor) -> float:
    """The largest |onnxruntime - torch| over the chunk for the same windows and noise."""
    torch_chunk = policy.predict_action(obs, noise=noise)["action_pred"].cpu().numpy()
    return float(np.abs(run_session(sess, obs, noise.cpu())["action_pred"] - torch_chunk).max())


def dataset_windows(cfg, n: int) -> tuple[dict, Path]:
    """n observation windows spread over the run's dataset (every stored point), as training cuts them."""
    from omp_bench.data.demos import dataset_for_run
    from omp_bench.data.replay import SequenceDataset

    path = dataset_for_run(cfg)
    h = cfg.horizon
    ds = SequenceDataset(path, h.horizon, h.n_obs_steps, h.n_action_steps, channels=6)
    ids = torch.linspace(0, len(ds) - 1, min(n, len(ds))).round().long()
    return ds.batch(ids)["obs"], path


def export_run(run_dir: Path, windows: int = CHECK_WINDOWS) -> dict:
    """Export a finished run's policy as RUN/export/policy.onnx, checked first (nothing is written when the check
    fails); returns the check's record, also written as RUN/export/onnx.json."""
    from omp_bench.core import rundir, stack, store
    from omp_bench.model.policy import load_policy

    export = rundir.require_export(run_dir)
    ort = require_onnx()
    policy = load_policy(export)
    cfg = rundir.read_config(run_dir)
    obs, dataset = dataset_windows(cfg, windows)
    if len(obs["agent_pos"]) < 2:
        raise UserError(f"dataset {dataset} has fewer than 2 observation windows to trace and check the graph on")
    model = to_onnx(policy, cfg, {k: v[:2] for k, v in obs.items()})
    sess = session(model)
    noise = torch.randn(len(obs["agent_pos"]), policy.horizon, policy.action_dim,
                        generator=torch.Generator().manual_seed(0))
    # the batch of every window, and the first alone (a robot's batch of 1)
    error = max(max_error(policy, sess, obs, noise),
                max_error(policy, sess, {k: v[:1] for k, v in obs.items()}, noise[:1]))
    if not error <= TOLERANCE:  # NaN fails too
        raise UserError(f"onnxruntime differs from torch by {error:.3g} > {TOLERANCE:g} on {run_dir}'s dataset; "
                        "nothing written")
    import onnx

    record = {"file": rundir.EXPORT_ONNX, "method": cfg.method, "nfe": policy.nfe, "max_abs_error": error,
              "tolerance": TOLERANCE, "windows": len(obs["agent_pos"]), "dataset": str(dataset),
              "inputs": {"point_cloud": ["batch", policy.n_obs_steps, "points", int(obs["point_cloud"].shape[-1])],
                         "agent_pos": ["batch", policy.n_obs_steps, int(obs["agent_pos"].shape[-1])],
                         "noise": ["batch", policy.horizon, policy.action_dim]},
              "outputs": {"action": ["batch", policy.n_action_steps, policy.action_dim],
                          "action_pred": ["batch", policy.horizon, policy.action_dim]},
              "opset": OPSET, "exporter": "torch.onnx.export (TorchScript, dynamo=False)",
              "versions": {**stack.versions(), "onnx": onnx.__version__, "onnxruntime": ort.__version__},
              "bytes": len(model)}
    store.atomic_write_bytes(export / rundir.EXPORT_ONNX, model)
    store.atomic_write_json(export / rundir.EXPORT_ONNX_CHECK, record)
    return record


def onnx_policy_session(export: Path, threads: int = 1):
    """The session of an export's policy.onnx (written by `omp-bench export --onnx`), or a one-line error."""
    from omp_bench.core import rundir

    path = Path(export) / rundir.EXPORT_ONNX
    if not path.exists():
        raise UserError(f"no {path}: run `omp-bench export --onnx RUN` first")
    return session(path, threads)

