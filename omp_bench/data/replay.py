"""The replay buffer in memory and the sequence sampler with DP3's padding.

A training sample is a window of `horizon` consecutive steps of one episode: the first `n_obs_steps` observations
and all `horizon` actions. Windows may start up to n_obs_steps - 1 steps before the episode and end up to
n_action_steps - 1 steps after it; out-of-episode steps repeat the edge step (the references' padding).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from omp_bench.core.errors import UserError
from omp_bench.core.transfer import to_device
from omp_bench.data.zarr_io import read_dataset


def window_index(episode_ends: np.ndarray, horizon: int, pad_before: int, pad_after: int) -> np.ndarray:
    """(n_windows, horizon) row indices into the buffer, edge-clamped within each episode."""
    rows = []
    start = 0
    offsets = np.arange(horizon)
    for end in episode_ends:
        length = int(end - start)
        first, last = -pad_before, length - horizon + pad_after
        for s in range(first, last + 1):
            rows.append(start + np.clip(s + offsets, 0, length - 1))
        start = int(end)
    return np.asarray(rows, dtype=np.int64).reshape(-1, horizon)


# the dataset may take this share of the accelerator's free memory (the rest: weights, optimiser, activations)
DEVICE_SHARE = 0.25


def placement(nbytes: int, device_type: str, free_bytes: int | None) -> str:
    """Where a dataset of `nbytes` lives for training on `device_type`: 'device' (all of it on the accelerator),
    'pinned' (page-locked host memory: too large for the accelerator) or 'host' (training on the CPU)."""
    if device_type == "cpu":
        return "host"
    if device_type != "cuda" or nbytes <= DEVICE_SHARE * free_bytes:  # other accelerators report no free memory
        return "device"
    return "pinned"


def _map(batch: dict, fn) -> dict:
    return {k: _map(v, fn) if isinstance(v, dict) else fn(v) for k, v in batch.items()}


def holdout_mask(n_episodes: int, ratio: float = 0.02, seed: int = 42) -> np.ndarray:
    """The references' validation split: round(ratio * n) episodes, at least one, chosen by a fixed seed.
    Returns True for training episodes."""
    n_val = min(max(1, round(ratio * n_episodes)), n_episodes - 1)
    rng = np.random.default_rng(seed)
    mask = np.ones(n_episodes, dtype=bool)
    mask[rng.choice(n_episodes, size=n_val, replace=False)] = False
    return mask


class SequenceDataset:
    """All training windows of a dataset, sampled in shuffled batches from a seeded torch.Generator."""

    def __init__(self, path: Path, horizon: int, n_obs_steps: int, n_action_steps: int, points: int | None = None,
                 holdout_validation: bool = False, channels: int = 3):
        """`channels`: the point-cloud channels kept (xyz, or 6: xyz+rgb for network.use_pc_color)."""
        arrays, ends = read_dataset(path)
        if holdout_validation:
            keep = holdout_mask(len(ends))
            starts = np.concatenate([[0], ends[:-1]])
            rows = np.concatenate([np.arange(s, e) for s, e, k in zip(starts, ends, keep) if k])
            arrays = {k: v[rows] for k, v in arrays.items()}
            ends = np.cumsum([e - s for s, e, k in zip(starts, ends, keep) if k])
        pc = arrays["point_cloud"]
        if points is not None:
            if points > pc.shape[1]:
                raise UserError(f"train.train_points={points} must be <= the {pc.shape[1]} points per cloud of "
                                f"dataset {path}")
            pc = pc[:, :points]  # the stored clouds are in FPS order: a prefix is an FPS subsample
        self.point_cloud = torch.from_numpy(np.ascontiguousarray(pc[..., :channels]))
        self.state = torch.from_numpy(arrays["state"].astype(np.float32))
        self.action = torch.from_numpy(arrays["action"].astype(np.float32))
        self.episode_ends = ends
        self.n_obs_steps = n_obs_steps
        self.index = torch.from_numpy(window_index(ends, horizon, n_obs_steps - 1, n_action_steps - 1))
        self.device, self.placement = torch.device("cpu"), "host"

    def __len__(self) -> int:
        return len(self.index)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"point_cloud": self.point_cloud, "state": self.state, "action": self.action, "index": self.index}

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors().values())

    def to_device(self, device) -> str:
        """Keep the buffer where batches are trained on: the whole of it on the accelerator when it fits
        (`placement`), so a batch is gathered there with no host copy; pinned host memory otherwise (each batch
        gathered on the host, copied without blocking). Returns the placement. The sampler's generator stays on
        the CPU, so the batches are the same on every device."""
        device = torch.device(device)
        free = torch.cuda.mem_get_info(device)[0] if device.type == "cuda" else None
        where = placement(self.nbytes, device.type, free)
        for name, t in self.tensors().items():
            setattr(self, name, t.to(device) if where == "device" else t.pin_memory() if where == "pinned" else t)
        self.device, self.placement = device, where
        return where

    @property
    def action_dim(self) -> int:
        return self.action.shape[-1]

    @property
    def state_dim(self) -> int:
        return self.state.shape[-1]

    def batch(self, ids: torch.Tensor) -> dict:
        """The windows `ids` (drawn on the host) gathered where the buffer is: the ids copied to the device without
        blocking the host (a pageable copy would wait for the queued step to finish)."""
        rows = self.index[to_device(ids, self.index.device)]  # (B, horizon)
        obs_rows = rows[:, : self.n_obs_steps]
        out = {"obs": {"point_cloud": self.point_cloud[obs_rows], "agent_pos": self.state[obs_rows]},
               "action": self.action[rows]}
        if self.placement == "pinned":  # a gather from pinned memory is pageable: pin the batch, copy async
            out = _map(out, lambda t: to_device(t, self.device))
        return out

    def batches_per_epoch(self, batch_size: int, drop_last: bool) -> int:
        """Steps of one full pass (train.drop_last): ceil(N / batch) when the partial last batch is kept, as the
        references' DataLoader does (drop_last false); floor(N / batch) when it is dropped (omp-bench before the
        setting). A dataset smaller than one batch is one batch either way. Training's step count, its
        learning-rate schedule and `epoch` all take the count from here."""
        n = len(self)
        return max(1, n // batch_size if drop_last else -(-n // batch_size))

    def epoch(self, batch_size: int, generator: torch.Generator, steps: int | None = None, *, drop_last: bool):
        """Batches of one epoch: a full shuffled pass of `batches_per_epoch` batches (the last one smaller when it
        is kept and the batch does not divide N), or `steps` full batches drawn with replacement when given."""
        n = len(self)
        if steps is None:
            perm = torch.randperm(n, generator=generator)
            for i in range(self.batches_per_epoch(batch_size, drop_last)):
                yield self.batch(perm[i * batch_size:(i + 1) * batch_size])
        else:
            for _ in range(steps):
                yield self.batch(torch.randint(0, n, (min(batch_size, n),), generator=generator))
