"""The disk and host memory a run needs, from its resolved config alone: no torch, no model, no simulator, so that
`omp-bench run --dry-run` can say what the 666-run paper sweep will take before anything starts.

The policy's parameter count is computed from the architecture (model/pointnet.py, model/unet1d.py) by the same
arithmetic the layers do; tests/core/test_budget.py holds it to the real model's count, and the byte counts to the
files a real run writes. What a run keeps, and so what it costs, is set by train.keep_top_k, train.kept_precision
and train.keep_resume_state (docs/protocol.md, "What a run keeps"):

- while it runs: checkpoints/latest.pt with everything a resume needs (the training weights, the EMA shadow, both
  AdamW moments: four float32 copies of the weights), rewritten through a temporary copy of itself; the top-k
  evaluations' EMA policies at train.kept_precision (best.pt is a hard link to the first of them);
- at the end: the top-k policies and the export (the final EMA policy, the last evaluation's top-k entry when it
  ranks, which then costs nothing more); latest.pt shrinks to the run's bookkeeping unless keep_resume_state.

Sizes are bytes (a GB is 10^9 bytes; Slurm's --mem counts GiB).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

BYTES_PER_VALUE = {"float32": 4, "float16": 2, "bfloat16": 2}
# torch.save's zip entry and pickle record for each tensor, and a file's own header: measured on the smoke and the
# paper networks (tests/core/test_budget.py), rounded up
TENSOR_OVERHEAD_BYTES = 400
FILE_OVERHEAD_BYTES = 4096
LOG_BYTES_PER_EVALUATION = 2048  # an eval.jsonl line (per-episode successes, seeds) and its status updates
LOG_BYTES_PER_LINE = 400  # a train.jsonl line
# A training process before any model: Python, torch, the simulator and its renderer, the demos: the smoke
# profile's whole run peaked at 0.85 GB RSS on the CPU (docs/results.md); CUDA's host-side context (its libraries,
# pinned staging buffers) adds about 1 GB on a GPU
PROCESS_HOST_BYTES_CPU = 1 * 10 ** 9
PROCESS_HOST_BYTES_GPU = 2 * 10 ** 9
ADAM_MOMENTS = 2  # AdamW's exp_avg and exp_avg_sq, each the size of the weights
EMA_HOST_COPIES = 1  # model/ema.py: the evaluated model's weights are the shadow


# -- the parameter count --------------------------------------------------------------------------------------
# Each layer is (values, tensors): a weight and a bias for every layer of the policy.
def _linear(i: int, o: int) -> tuple[int, int]:
    return i * o + o, 2


def _conv(i: int, o: int, k: int) -> tuple[int, int]:
    return i * o * k + o, 2


def _norm(o: int) -> tuple[int, int]:  # GroupNorm or LayerNorm: a weight and a bias per channel
    return 2 * o, 2


def _sum(*layers: tuple[int, int]) -> tuple[int, int]:
    return sum(n for n, _ in layers), sum(t for _, t in layers)


def _times(n: int, layer: tuple[int, int]) -> tuple[int, int]:
    return n * layer[0], n * layer[1]


def _residual_block(i: int, o: int, cond: int, k: int) -> tuple[int, int]:
    """ConditionalResidualBlock1D: two conv blocks (conv, GroupNorm), the FiLM encoder, a 1x1 residual conv when
    the width changes."""
    return _sum(_conv(i, o, k), _norm(o), _conv(o, o, k), _norm(o), _linear(cond, 2 * o),
                _conv(i, o, 1) if i != o else (0, 0))


def _time_mlp(dim: int) -> tuple[int, int]:
    return _sum(_linear(dim, 4 * dim), _linear(4 * dim, dim))


def encoder_parameters(net, state_dim: int) -> tuple[tuple[int, int], int]:
    """DP3Encoder's (values, tensors) and its output width (PointNet with LayerNorms, the state MLP)."""
    layers, prev = [], 6 if net.use_pc_color else 3
    for d in net.pointnet_dims:
        layers += [_linear(prev, d), _norm(d)]
        prev = d
    layers += [_linear(prev, net.pointcloud_feature_dim), _norm(net.pointcloud_feature_dim)]
    prev = state_dim
    for d in net.state_mlp_dims:
        layers.append(_linear(prev, d))
        prev = d
    return _sum(*layers), net.pointcloud_feature_dim + prev


def unet_parameters(net, action_dim: int, global_cond_dim: int, uses_r: bool) -> tuple[int, int]:
    """ConditionalUnet1D's (values, tensors)."""
    k, dims = net.kernel_size, [action_dim, *net.down_dims]
    cond = net.step_embed_dim + global_cond_dim
    layers = [_times(2 if uses_r else 1, _time_mlp(net.step_embed_dim))]
    stages = list(zip(dims[:-1], dims[1:]))
    for i, (d_in, d_out) in enumerate(stages):
        layers += [_residual_block(d_in, d_out, cond, k),
                   _times(net.blocks_per_stage - 1, _residual_block(d_out, d_out, cond, k))]
        if i < len(stages) - 1:
            layers.append(_conv(d_out, d_out, 3))  # down-sampling
    mid = net.down_dims[-1]
    layers.append(_times(net.mid_blocks, _residual_block(mid, mid, cond, k)))
    for d_in, d_out in reversed(stages[1:]):
        layers += [_residual_block(2 * d_out, d_in, cond, k),
                   _times(net.blocks_per_stage - 1, _residual_block(d_in, d_in, cond, k)),
                   _conv(d_in, d_in, 4)]  # up-sampling (transposed)
    start = net.down_dims[0]
    layers += [_conv(start, start, k), _norm(start), _conv(start, action_dim, 1)]
    return _sum(*layers)


def policy_parameters(cfg, action_dim: int, state_dim: int, uses_r: bool) -> tuple[int, int]:
    """The Policy's (parameter count, parameter tensors) (model/policy.py): encoder + UNet; the normalisers hold
    buffers only (NORMALISER_TENSORS)."""
    encoder, features = encoder_parameters(cfg.network, state_dim)
    return _sum(encoder, unet_parameters(cfg.network, action_dim, features * cfg.horizon.n_obs_steps, uses_r))


NORMALISER_TENSORS = 6  # scale and offset of the action, agent_pos and point_cloud normalisers


def normaliser_values(action_dim: int, state_dim: int, net) -> int:
    return 2 * (action_dim + state_dim + (6 if net.use_pc_color else 3))


# -- the budget of one run ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunBudget:
    """What one run writes and holds, in bytes."""
    parameters: int
    latest_bytes: int  # checkpoints/latest.pt while the run goes on (everything a resume needs)
    policy_bytes: int  # one kept EMA policy (a top-k entry, the export) at train.kept_precision
    running_bytes: int  # the most the folder holds while the run goes on
    final_bytes: int  # at the end, the last evaluation among the top k (its entry is the export)
    final_worst_bytes: int  # at the end, the last evaluation outside the top k
    resume_host_bytes: int  # host memory of a process that resumes on a GPU (the checkpoint is read to the host)
    resume_host_bytes_cpu: int  # ... that trains on the CPU (the training state lives there as well)
    evaluations: int
    kept_policies: int  # top-k files at the end


def evaluations(cfg) -> int:
    """Evaluations of a run: at epoch 0, every eval_every epochs, and at the last epoch (none: eval.enabled
    false)."""
    if not cfg.eval.enabled:
        return 0
    every, epochs = cfg.train.eval_every, cfg.epochs
    return epochs // every + 1 + (1 if epochs % every else 0)


def checkpoints(cfg) -> int:
    """Checkpoints of a run without evaluation (run/train.py): every checkpoint_every epochs and at the last."""
    every, epochs = cfg.train.checkpoint_every or cfg.train.eval_every, cfg.epochs
    return epochs // every + (1 if epochs % every else 0)


def steps(cfg, demo_steps: int | None = None) -> int:
    """Training steps of a run (an epoch of the paper: ceil(demo sequences / batch))."""
    t = cfg.train
    if t.steps_per_epoch:
        return t.steps_per_epoch * cfg.epochs
    sequences = demo_steps or cfg.data.demos * cfg.env.episode_length  # demos are at most an episode long
    per_epoch = sequences // t.batch_size if t.drop_last else math.ceil(sequences / t.batch_size)
    return per_epoch * cfg.epochs


def sizes_of(cfg, task: str) -> tuple[int, int, int | None]:
    """(action_dim, state_dim, dataset rows or None) of a run: its dataset's (data.dataset, from the arrays'
    metadata) when given, else the task's. A simulator task's dataset has the task's sizes (preflight.dataset
    refuses any other)."""
    from omp_bench.envs import tasks

    if cfg.data.dataset:
        from pathlib import Path

        from omp_bench.data.zarr_io import sizes

        found = sizes(Path(cfg.data.dataset).expanduser())
        return found["action"], found["state"], found["rows"]
    return (*tasks.dims(task), None)


def run_budget(cfg, task: str | None = None) -> RunBudget:
    """The budget of a resolved RunConfig (its method and task give the UNet's inputs); `task` stands for the
    config's own where a config is a template shared by the tasks of a family (a sweep's plan)."""
    from omp_bench.methods import registry

    action_dim, state_dim, rows = sizes_of(cfg, task or cfg.task)
    params, n_tensors = policy_parameters(cfg, action_dim, state_dim, registry.get(cfg.method).uses_r)
    buffers = normaliser_values(action_dim, state_dim, cfg.network) * 4 + NORMALISER_TENSORS * TENSOR_OVERHEAD_BYTES
    fp32_copy = params * 4 + n_tensors * TENSOR_OVERHEAD_BYTES
    # the training weights, the EMA shadow and the two moments (and AdamW's per-tensor step counts)
    latest = (2 + ADAM_MOMENTS) * fp32_copy + buffers + n_tensors * (4 + TENSOR_OVERHEAD_BYTES) \
        + FILE_OVERHEAD_BYTES
    policy = params * BYTES_PER_VALUE[cfg.train.kept_precision] + n_tensors * TENSOR_OVERHEAD_BYTES + buffers \
        + FILE_OVERHEAD_BYTES
    n_evals = evaluations(cfg)
    kept = min(cfg.train.keep_top_k, n_evals if cfg.eval.enabled else checkpoints(cfg))
    logs = n_evals * LOG_BYTES_PER_EVALUATION + steps(cfg, rows) // cfg.train.log_every * LOG_BYTES_PER_LINE \
        + 4 * FILE_OVERHEAD_BYTES
    # best.pt is a hard link to the first top-k entry; without evaluation, to the last one or a reference to the
    # export (run/keep.py finish)
    best = 0 if kept or not cfg.eval.enabled else policy
    # latest.pt is replaced through a temporary file beside it, and so is the top-k entry being written
    running = 2 * latest + (kept + 1) * policy + best + logs
    end_latest = latest if cfg.train.keep_resume_state else FILE_OVERHEAD_BYTES
    final = kept * policy + (0 if kept else policy) + best + end_latest + logs
    final_worst = final + (policy if kept and cfg.eval.enabled else 0)  # unevaluated: the last is always kept
    on_gpu = latest + PROCESS_HOST_BYTES_GPU
    # on the CPU the policy, its gradients, the moments and the EMA copies live in host memory beside the checkpoint
    on_cpu = latest + PROCESS_HOST_BYTES_CPU + (2 + ADAM_MOMENTS + EMA_HOST_COPIES) * fp32_copy
    return RunBudget(params, latest, policy, running, final, final_worst, on_gpu, on_cpu, n_evals, kept)


@dataclass(frozen=True)
class SweepBudget:
    runs: int
    largest: RunBudget  # the run with the most disk at the end
    final_bytes: int  # every run at its end (each one's last evaluation among its top k)
    final_worst_bytes: int
    in_progress_bytes: int  # what one running run holds beyond its end state, at most
    resume_host_bytes: int  # the most host memory a resume of any of the runs needs (on a GPU)
    resume_host_bytes_cpu: int


def sweep_budget(runs) -> SweepBudget:
    """The budget of many runs, each a (config, task) pair: runs that share a template and a task are counted once,
    then multiplied. The task is each run's own: a family's template carries whichever task resolved it first, and
    the tasks' action and state sizes change the network."""
    by_template: dict[tuple[int, str], tuple[RunBudget, int]] = {}
    for cfg, task in runs:
        b, n = by_template.get((id(cfg), task), (None, 0))
        by_template[(id(cfg), task)] = (b or run_budget(cfg, task), n + 1)
    budgets = [(b, n) for b, n in by_template.values()]
    if not budgets:
        empty = run_budget_empty()
        return SweepBudget(0, empty, 0, 0, 0, 0, 0)
    return SweepBudget(
        runs=sum(n for _, n in budgets), largest=max((b for b, _ in budgets), key=lambda b: b.final_bytes),
        final_bytes=sum(b.final_bytes * n for b, n in budgets),
        final_worst_bytes=sum(b.final_worst_bytes * n for b, n in budgets),
        in_progress_bytes=max(b.running_bytes - b.final_bytes for b, _ in budgets),
        resume_host_bytes=max(b.resume_host_bytes for b, _ in budgets),
        resume_host_bytes_cpu=max(b.resume_host_bytes_cpu for b, _ in budgets))


def run_budget_empty() -> RunBudget:
    return RunBudget(0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def slurm_mem_gb(host_bytes: int) -> int:
    """Slurm's --mem (GiB) for a run whose resume needs host_bytes: a quarter more, for the allocator and the
    page cache of the checkpoint being read."""
    return max(1, math.ceil(host_bytes * 1.25 / 2 ** 30))


def folder_bytes(folder) -> int:
    """The bytes a folder holds on disk, each file counted once however many names it has (best.pt is a hard link
    to a top-k entry), as `du --apparent-size` counts them."""
    import contextlib
    from pathlib import Path

    seen, total = set(), 0
    for path in Path(folder).rglob("*"):
        with contextlib.suppress(FileNotFoundError):
            st = path.lstat()
            if path.is_file() and not path.is_symlink() and (st.st_dev, st.st_ino) not in seen:
                seen.add((st.st_dev, st.st_ino))
                total += st.st_size
    return total


def size(n: int) -> str:
    """Bytes in words: 512 MB, 3.06 GB, 1.7 TB (powers of 10)."""
    for unit, scale in (("TB", 10 ** 12), ("GB", 10 ** 9), ("MB", 10 ** 6), ("kB", 10 ** 3)):
        if n >= scale:
            value = n / scale
            return f"{value:.3g} {unit}" if value < 100 else f"{value:.0f} {unit}"
    return f"{n} B"
