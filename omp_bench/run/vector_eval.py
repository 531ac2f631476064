"""One evaluation's episodes on N environment worker processes, the policy's calls overlapped with their steps: how a
run on a GPU evaluates on N workers (one copy of the network serves them all; on the CPU the workers run whole
episodes with their own copies instead: run/episode_pool.py).

Each worker is a gymnasium AsyncVectorEnv of ONE `omp_bench/<task>` environment (spawned, built without torch:
run/env_worker.py), not one AsyncVectorEnv of N: that one steps its environments in lock step, one step per round
trip, so its workers idled while the main process ran the policy for all of them and the main process idled while
they stepped (the whole `reeval --workers 2` took 0.75x one worker's time). Here the main process runs the policy for
one worker while the others step, and a worker steps a whole action chunk per call (`PointCloudTaskEnv.step_chunk`):
one round trip per decision.

Every episode runs as `episode.run_episode` runs it on one environment: its sampler noise from its own generator
seeded with its seed, the policy at batch 1 (`episode.next_chunk`), only the observations its window reads
(run/window.py), its rewards summed in step order. So per-episode results equal one worker's exactly, whichever
worker an episode lands on (tests/envs/test_gymnasium_envs.py). Recorded episodes (videos) run on the workers too:
their colour frames come back with each chunk.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import torch

from omp_bench.run import window as obs_window
from omp_bench.run.env_worker import WorkerPool


@dataclass
class _Episode:
    """The main process's side of one episode in flight on a worker."""

    index: int  # its place in the evaluation's seed list
    seed: int
    generator: torch.Generator
    recorder: object = None  # a video.EpisodeRecorder, for a recorded episode
    window: deque = None
    rewards: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    chunk: int = 0


def run_episodes(pool: WorkerPool, policy, seeds: list[int], device, observe_every_step: bool = False,
                 recorders: dict | None = None) -> list[dict]:
    """One dict per episode (seed, success, success_steps, return), in the order of `seeds`. `recorders`: an
    EpisodeRecorder per index of `seeds` whose episode is recorded (its frames rendered in colour)."""
    from omp_bench.run.episode import episode_result, next_chunk

    recorders = recorders or {}
    read = obs_window.read_steps(pool.episode_length, policy.n_obs_steps, policy.n_action_steps,
                                 every_step=observe_every_step).tolist()
    results: list[dict | None] = [None] * len(seeds)
    waiting = iter(range(len(seeds)))
    active: dict[int, _Episode] = {}

    def begin(worker: int) -> None:
        index = next(waiting, None)
        if index is None:
            active.pop(worker, None)
            return
        seed = int(seeds[index])
        policy.reset()
        active[worker] = _Episode(index, seed, torch.Generator(device=device).manual_seed(seed), recorders.get(index))
        pool.envs[worker].call_async("begin_episode", seed, read, active[worker].recorder is not None)

    def decide(worker: int, episode: _Episode) -> None:
        actions = next_chunk(policy, episode.window, episode.generator, device)
        episode.chunk += 1
        pool.envs[worker].call_async("step_chunk", actions, episode.recorder is not None)

    for worker in range(min(len(pool), len(seeds))):
        begin(worker)
    while active:
        for worker in list(active):  # in turn: while this one's reply is handled, the others step
            episode = active[worker]
            reply = pool.envs[worker].call_wait()[0]
            if episode.window is None:  # the reset's observation
                episode.window = deque([reply["obs"]] * policy.n_obs_steps, maxlen=policy.n_obs_steps)
                if episode.recorder is not None:
                    episode.recorder.frame(reply["frame"], 0, 0, False, False)
                decide(worker, episode)
                continue
            _take_chunk(episode, reply)
            if reply["done"]:
                results[episode.index] = episode_result(episode.seed, reply["info"]["episode_success"],
                                                        reply["info"]["success_steps"], episode.rewards)
                begin(worker)
            else:
                decide(worker, episode)
    return results


def _take_chunk(episode: _Episode, reply: dict) -> None:
    for i, obs in enumerate(reply["obs"]):
        episode.window.append(obs)  # None where not observed: such a step never reaches a window
        episode.rewards.append(reply["reward"][i])
        episode.flags.append(reply["success"][i])
        if episode.recorder is not None:
            episode.recorder.frame(reply["frames"][i], len(episode.flags), episode.chunk, i == 0, reply["success"][i])
