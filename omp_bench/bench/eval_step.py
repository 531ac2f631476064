"""Where an evaluation decision's time goes: seeded episodes of an (untrained) policy rolled out by the evaluator
(run/evaluate.py, one environment in this process), with the pieces of every step timed in place: the policy's
call, the environment's step, MuJoCo's physics (mj_step: the bare physics step), the scene update, mjr_render, the
read-back (mjr_readPixels and the renderer's depth conversion), the back-projection, the crop and farthest point
sampling. Each piece's time is its own (exclusive: a piece called inside another counts once), per decision, wall
and CPU time of this process (Mesa's software renderer draws on threads of its own, which CPU time includes).

The clouds the rollout sampled are kept, and today's sampler (omp_bench/envs/fps.py) and the exact FPS variants that
fpsample offers are timed on them against fpsample's exact loop (fpsample.fps_sampling, the evaluator's sampler
before issue 23) in interleaved rounds, with whether each returns its indices.
"""
from __future__ import annotations

import functools
import sys
import time
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

SEED_BASE = 700  # any fixed seeds


@dataclass
class Stage:
    name: str
    calls_per_decision: float
    wall_ms: float  # per decision, exclusive of the stages nested in it
    cpu_ms: float
    wall_share: float  # of the decision's whole wall time


class StageClock:
    """Exclusive wall and CPU time per stage of functions wrapped with `patch` (a stage's time excludes the stages
    called inside it), and their call counts."""

    def __init__(self):
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._nested: list[list[float]] = []  # per open call: [wall, cpu] spent in stages nested in it

    def timed(self, fn: Callable, stage: str) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            self._nested.append([0.0, 0.0])
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                inner = self._nested.pop()
                self.wall[stage] += wall - inner[0]
                self.cpu[stage] += cpu - inner[1]
                self.calls[stage] += 1
                if self._nested:
                    self._nested[-1][0] += wall
                    self._nested[-1][1] += cpu

        return wrapper

    @contextmanager
    def patch(self, owner, attr: str, stage: str) -> Iterator[None]:
        original = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        setattr(owner, attr, self.timed(getattr(owner, attr), stage))
        try:
            yield
        finally:
            setattr(owner, attr, original)

    @contextmanager
    def patch_everywhere(self, fn: Callable, stage: str, package: str = "omp_bench.envs") -> Iterator[None]:
        """Wrap `fn` in every loaded module of `package` that holds it (its own and those that imported it)."""
        with replaced_everywhere(fn, self.timed(fn, stage), package):
            yield


def stage_patches(clock: StageClock, env, policy, stack: ExitStack, clouds: list) -> None:
    """Every timed piece of an evaluation step, patched for the lifetime of `stack`."""
    import mujoco
    import mujoco.renderer

    from omp_bench.envs import pointcloud

    env_type = type(env)
    stack.enter_context(clock.patch(policy, "predict_action", "policy (predict_action)"))
    stack.enter_context(clock.patch(env_type, "step", "env step (task logic, rewards)"))
    stack.enter_context(clock.patch(env_type, "observe", "observation (assembly)"))
    stack.enter_context(clock.patch(mujoco, "mj_step", "physics (mj_step)"))
    stack.enter_context(clock.patch(mujoco.Renderer, "update_scene", "render: scene update"))
    stack.enter_context(clock.patch(mujoco.renderer._render, "mjr_render", "render: mjr_render"))
    stack.enter_context(clock.patch(mujoco.renderer._render, "mjr_readPixels", "read-back: mjr_readPixels"))
    stack.enter_context(clock.patch(mujoco.Renderer, "render", "read-back: depth conversion, copy"))
    if hasattr(env_type, "reference_points"):
        stack.enter_context(clock.patch(env_type, "reference_points", "back-projection"))
    stack.enter_context(clock.patch(pointcloud.DepthCamera, "world_points", "back-projection"))
    stack.enter_context(clock.patch_everywhere(pointcloud.make_cloud, "crop: gather, colour, pad"))
    stack.enter_context(clock.patch(pointcloud.CropBox, "mask", "crop: mask"))

    timed_fps = clock.timed(pointcloud.farthest_point_sample, "farthest point sampling")

    def keep_cloud(xyz, n, *args, **kwargs):  # the cloud is kept outside the timed call: its copy is not FPS's
        clouds.append((np.array(xyz, dtype=np.float32), n))
        return timed_fps(xyz, n, *args, **kwargs)

    stack.enter_context(replaced_everywhere(pointcloud.farthest_point_sample, keep_cloud))


@contextmanager
def replaced_everywhere(fn: Callable, replacement: Callable, package: str = "omp_bench.envs") -> Iterator[None]:
    """`fn` replaced in every loaded module of `package` that holds it (its own and those that imported it)."""
    owners = [m for name, m in list(sys.modules.items())
              if name.startswith(package) and getattr(m, fn.__name__, None) is fn]
    for m in owners:
        setattr(m, fn.__name__, replacement)
    try:
        yield
    finally:
        for m in owners:
            setattr(m, fn.__name__, fn)


def measure_eval_step(method: str, task: str, profile: str, episodes: int, episode_length: int | None
                      ) -> tuple[list[Stage], dict, list]:
    """(stages per decision, totals, the clouds FPS was called on) over `episodes` seeded episodes after one
    untimed one."""
    import torch

    from omp_bench.bench.profiling import build
    from omp_bench.core.config import resolve
    from omp_bench.run.evaluate import Evaluator

    torch.set_num_threads(1)
    overrides = {"env": {"episode_length": episode_length}} if episode_length else {}
    cfg = resolve(method, task, 0, profile, overrides)
    torch.manual_seed(0)
    policy = build(cfg, "cpu").eval()
    evaluator = Evaluator(cfg, "cpu", workers=1)
    clock, clouds = StageClock(), []
    try:
        evaluator.rollouts(policy, [SEED_BASE - 1])  # warm-up: first-call costs are not an evaluation's
        with ExitStack() as stack:
            stage_patches(clock, evaluator.env, policy, stack, clouds)
            t0, c0 = time.perf_counter(), time.process_time()
            evaluator.rollouts(policy, list(range(SEED_BASE, SEED_BASE + episodes)))
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        evaluator.close()
    decisions = clock.calls["policy (predict_action)"]
    env_steps = clock.calls["env step (task logic, rewards)"]
    stages = [Stage(name, clock.calls[name] / decisions, 1e3 * clock.wall[name] / decisions,
                    1e3 * clock.cpu[name] / decisions, clock.wall[name] / wall) for name in clock.wall]
    stages.sort(key=lambda s: -s.wall_ms)
    attributed_wall, attributed_cpu = sum(clock.wall.values()), sum(clock.cpu.values())
    stages.append(Stage("rest of the evaluator's loop", 1.0, 1e3 * (wall - attributed_wall) / decisions,
                        1e3 * (cpu - attributed_cpu) / decisions, (wall - attributed_wall) / wall))
    totals = {"decisions": decisions, "env_steps": env_steps, "episodes": episodes,
              "decision_wall_ms": 1e3 * wall / decisions, "decision_cpu_ms": 1e3 * cpu / decisions,
              "mj_step_calls_per_env_step": clock.calls["physics (mj_step)"] / env_steps,
              "bare_physics_ms_per_env_step": 1e3 * clock.wall["physics (mj_step)"] / env_steps}
    return stages, totals, clouds


# -- exact FPS: today's (omp_bench.envs.fps) and fpsample's variants against fpsample's exact loop ---------------
REFERENCE_FPS = "fpsample fps_sampling (the reference)"


def fps_variants(n_points: int) -> dict[str, Callable[[np.ndarray, int], np.ndarray]]:
    """Today's sampler and fpsample's exact ones, each from index 0 as omp_bench's farthest_point_sample starts;
    the bucket (QuickFPS) ones at every kd-tree height 3..7 that the cloud allows."""
    import fpsample

    from omp_bench.envs.pointcloud import farthest_point_sample

    # today's row times the evaluator's own call (pointcloud.farthest_point_sample, envs/fps.py inside)
    variants = {REFERENCE_FPS: lambda x, n: fpsample.fps_sampling(x, n, start_idx=0),
                "omp_bench.envs.fps (today, numba)": lambda x, n: farthest_point_sample(x, n, 0),
                "bucket_fps_kdtree_sampling": lambda x, n: fpsample.bucket_fps_kdtree_sampling(x, n, start_idx=0)}
    for h in range(3, 8):
        if 2 ** h <= n_points:
            variants[f"bucket_fps_kdline_sampling h={h}"] = (
                lambda h: lambda x, n: fpsample.bucket_fps_kdline_sampling(x, n, h, start_idx=0))(h)
    return variants


def compare_fps(clouds: list, rounds: int, max_clouds: int = 40):
    """(interleaved timings of each variant over the same clouds, in milliseconds per cloud, {variant: clouds with
    fpsample.fps_sampling's indices}, clouds compared). Clouds with no more points than asked for are skipped (FPS returns all of them)."""
    from omp_bench.bench import interleaved

    sampled = [(x, n) for x, n in clouds if len(x) > n]
    sampled = sampled[:: max(1, len(sampled) // max_clouds)][:max_clouds]
    if not sampled:
        return [], {}, 0
    variants = fps_variants(min(len(x) for x, _ in sampled))
    reference = [variants[REFERENCE_FPS](x, n) for x, n in sampled]
    same = {name: sum(np.array_equal(f(x, n), ref) for (x, n), ref in zip(sampled, reference))
            for name, f in variants.items()}
    calls = {name: (lambda f: lambda: [f(x, n) for x, n in sampled])(f) for name, f in variants.items()}
    times = interleaved.time_interleaved(calls, rounds, warmup=1)
    per_cloud_ms = {clock: {name: 1e3 * t / len(sampled) for name, t in by_name.items()}
                    for clock, by_name in times.items()}
    return interleaved.summarise(per_cloud_ms, reference=REFERENCE_FPS), same, len(sampled)


def markdown(stages: list[Stage], totals: dict, fps_rows, same: dict, compared: int, header: dict) -> str:
    from dataclasses import asdict

    from omp_bench.bench import interleaved
    from omp_bench.bench.profiling import markdown as table

    per_step = totals["decision_wall_ms"] * totals["decisions"] / totals["env_steps"]
    lines = [table({**header, "decisions": totals["decisions"], "env steps": totals["env_steps"]},
                   [asdict(s) for s in stages],
                   [("name", "stage"), ("calls_per_decision", "calls / decision"), ("wall_ms", "wall ms / decision"),
                    ("cpu_ms", "CPU ms / decision"), ("wall_share", "share of wall")]),
             f"A decision: {totals['decision_wall_ms']:.2f} ms wall, {totals['decision_cpu_ms']:.2f} ms CPU, "
             f"{totals['env_steps'] / totals['decisions']:.2f} env steps. The bare physics step (mj_step, "
             f"{totals['mj_step_calls_per_env_step']:.2f} calls an env step): "
             f"{totals['bare_physics_ms_per_env_step']:.3f} ms wall an env step, of {per_step:.2f} ms.", ""]
    if fps_rows:
        rows = [{**asdict(r), "same": f"{same[r.name]}/{compared}"} for r in fps_rows]
        columns = [(key, title.replace("(s)", "(ms per cloud)")) for key, title in interleaved.COLUMNS]
        lines += [f"Exact FPS on {compared} of the clouds this rollout sampled ('same indices': clouds on which the "
                  f"variant returns fpsample.fps_sampling's indices, in order):", "",
                  table({"variants": len(same)}, rows, [*columns, ("same", "same indices")])]
    return "\n".join(lines) + "\n"
