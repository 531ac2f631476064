"""Re-evaluation of one fixed checkpoint on fresh seeds: `omp-bench reeval --run DIR --episodes 100`.

The paper's top-5 score picks the best of many 20-episode evaluations on the same seeds, which is optimistic. This
evaluates one checkpoint chosen in advance (`best`: the EMA model of the best training evaluation; `last`: the
EMA model at the latest checkpoint) on episode seeds that no training evaluation of the run used, and writes
reeval-<checkpoint>.json into the run folder: the seeds, every episode's success, the device and the versions.

`top5` re-evaluates each of the run's top-5 checkpoints (kept by `train.keep_top_k`) on the same fresh seeds and
reports their mean beside the logged top-5: the same quantity, without selecting on the very sample that is
scored (`table --score top5-reeval`). `--video K` writes the first K episodes as MP4 beside the JSON.
"""
from __future__ import annotations

import time
from pathlib import Path

from omp_bench.core import stack as envinfo
from omp_bench.core import cores, rundir, store
from omp_bench.core.errors import UserError, unknown
from omp_bench.run import env_worker

TOP = "top5"  # the top-k checkpoints re-evaluated together (train.keep_top_k must be at least 5)
TOP_K = 5
CHECKPOINTS = tuple(rundir.CHECKPOINT_FILES) + (TOP,)
# Training evaluations use seeds seed_base + 1000 * seed + i for i < eval.episodes; re-evaluation starts this far
# above, so the two never meet (checked against the run's eval.jsonl all the same).
SEED_OFFSET = 100_000_000


def load_checkpoint_policy(run_dir: Path, checkpoint: str, device: str):
    """The EMA policy of a run's checkpoint, rebuilt from the run's config; returns (cfg, policy, info)."""
    run_dir = Path(run_dir)
    path = rundir.checkpoint_file(run_dir, checkpoint)  # refuses a name other than best / last
    return load_policy_file(run_dir, path, checkpoint, device)


def load_policy_file(run_dir: Path, path: Path, checkpoint: str, device: str):
    """load_checkpoint_policy for one checkpoint file of the run (best.pt, latest.pt or a top-k file)."""
    import torch

    from omp_bench.model.ema import EMA
    from omp_bench.model.policy import build_policy
    from omp_bench.run import keep
    from omp_bench.run.train import load_checkpoint

    cfg = rundir.read_config(run_dir)
    if not path.exists():
        raise UserError(f"run folder {run_dir} has no {path.relative_to(run_dir)} (has the run evaluated yet?)")
    ck = load_checkpoint(path)
    state = keep.policy_state(run_dir, ck)  # a finished run's last (and its last top-k entry): the export
    # the normalisers' statistics (buffers of the state dict) carry the dataset's dimensions: no dataset needed
    action_dim, state_dim = state["norm.action.scale"].shape[0], state["norm.agent_pos.scale"].shape[0]
    policy = build_policy(cfg, action_dim, state_dim, device)
    policy.load_state_dict(state)
    if "ema" in ck:  # a running run's latest.pt holds the training weights and the EMA shadow: the EMA model
        ema = EMA(policy, cfg.train.ema_power, cfg.train.ema_max)
        ema.load_state_dict(ck["ema"])
        policy = ema.sync(policy)
    policy.to(torch.device(device)).eval()
    info = {"checkpoint": checkpoint, "checkpoint_file": str(path.relative_to(run_dir)),
            "checkpoint_epoch": ck.get("epoch"), "checkpoint_success_rate": ck.get("success_rate"),
            "checkpoint_precision": keep.stored_precision(state)}
    return cfg, policy, info


def fresh_seeds(cfg, run_dir: Path, episodes: int) -> list[int]:
    from omp_bench.run.evaluate import episode_seeds

    seeds = episode_seeds(cfg, episodes, offset=SEED_OFFSET)
    used = {s for r in rundir.evaluations(run_dir) for s in r.get("seeds", [])}
    if used & set(seeds):
        raise UserError(f"re-evaluation seeds overlap the run's training evaluation seeds "
                        f"(e.g. {min(used & set(seeds))}); lower --episodes")
    return seeds


def top_files(run_dir: Path) -> list[tuple[int, Path]]:
    """(epoch, file) of the run's top-5 checkpoints, best first; UserError when it kept fewer than 5."""
    from omp_bench.run import topk

    files = rundir.top_checkpoints(run_dir)
    chosen = [(e, files[e]) for _, e in topk.ranked(run_dir)[:TOP_K]]
    if len(chosen) < TOP_K:
        raise UserError(f"run folder {run_dir} keeps {len(chosen)} top checkpoints in "
                        f"{rundir.CHECKPOINTS}/{rundir.TOP}/, {TOP} needs {TOP_K} (train.keep_top_k >= {TOP_K} "
                        "and at least 5 evaluations)")
    return chosen


def _episodes(evaluator, policy, seeds: list[int], videos: int, video_path, label: str, progress, done: int,
              total: int) -> list[float]:
    """Every episode's success, in blocks of about 10 (whole rounds of the parallel environments) so that a long
    re-evaluation can show its progress."""
    per_episode: list[float] = []
    block = max(1, 10 // evaluator.workers) * evaluator.workers
    for i in range(0, len(seeds), block):
        per_episode += evaluator.evaluate(policy, seeds[i:i + block], max(0, videos - i), video_path,
                                          label)["per_episode"]
        if progress:
            progress(done + len(per_episode), total)
    return per_episode


def checkpoint_result(info: dict, per_episode: list[float]) -> dict:
    """One re-evaluated checkpoint: its info, every episode's success (Adroit's can be a half), their sum and rate."""
    return {**info, "per_episode": per_episode, "successes": float(sum(per_episode)),
            "success_rate": float(sum(per_episode) / len(per_episode))}


def top_result(rows: list[dict]) -> dict:
    """The top-5 re-evaluation of its checkpoints' results: the mean of their success rates (the logged top5's
    counterpart) and the episodes behind it, pooled, for its Wilson interval."""
    return {"success_rate": float(sum(r["success_rate"] for r in rows) / len(rows)),
            "successes": float(sum(r["successes"] for r in rows)),
            "episodes_total": sum(len(r["per_episode"]) for r in rows)}


def reevaluate(run_dir: Path, episodes: int = 100, checkpoint: str = "best", device: str | None = None,
               progress=None, videos: int = 0, workers: int | None = None) -> dict:
    """Evaluate a run's fixed checkpoint (or each of its top-5) on `episodes` fresh seeded episodes; writes
    reeval-<checkpoint>.json, and the first `videos` episodes as reeval-<checkpoint>[-epoch<e>]-seed<s>.mp4."""
    if checkpoint not in CHECKPOINTS:
        raise unknown("checkpoint", checkpoint, CHECKPOINTS)
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, not {episodes}")
    if not 0 <= videos <= episodes:
        raise UserError(f"--video must be between 0 and --episodes ({episodes}), not {videos}")
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be at least 1, not {workers}")
    run_dir = Path(run_dir)
    cfg = rundir.read_config(run_dir)  # refuses a folder without config.yaml
    if cfg.without_simulator:
        raise UserError(f"run folder {run_dir} was trained on dataset {cfg.data.dataset} without a simulator "
                        f"(its task {cfg.task!r} is a label): there is no environment to evaluate it in")
    targets = top_files(run_dir) if checkpoint == TOP else [(None, rundir.checkpoint_file(run_dir, checkpoint))]
    seeds = fresh_seeds(cfg, run_dir, episodes)
    # the workers start now, while this process loads torch and the policy, where the device needs no torch to name
    # ("auto" does: then the Evaluator starts them)
    workers, requested = cores.eval_workers(workers or cfg.eval.workers), device or cfg.train.device
    pool = env_worker.start_workers(cfg, workers, requested) if workers > 1 and requested != "auto" else None
    t0 = time.time()
    rows, evaluator = [], None
    try:
        import torch  # after the checks above: a bad option is refused without loading torch and the simulator

        from omp_bench.model.conv import resolve_conv_impl
        from omp_bench.report import scoring
        from omp_bench.run.evaluate import Evaluator

        cores.use(cfg.train.threads)  # as the run trained: the cores given (core/cores.py)
        device = envinfo.resolve_device(device or cfg.train.device)
        evaluator = Evaluator(cfg, device, workers=workers, pool=pool)
        for epoch, path in targets:
            name = checkpoint if epoch is None else f"{checkpoint}-epoch{epoch}"
            cfg, policy, info = load_policy_file(run_dir, path, checkpoint, device)
            per_episode = _episodes(evaluator, policy, seeds, videos,
                                    lambda s, n=name: rundir.reeval_video_file(run_dir, n, s),
                                    f"{cfg.method} {name}", progress, len(rows) * len(seeds),
                                    len(targets) * len(seeds))
            rows.append(checkpoint_result(info, per_episode))
    finally:
        if evaluator is not None:
            evaluator.close()  # and with it the pool
        elif pool is not None:
            pool.close()
    common = {"config_hash": cfg.config_hash(), "task": cfg.task, "method": cfg.method, "seed": cfg.seed,
              "episodes": len(seeds), "seeds": seeds, "seconds": round(time.time() - t0, 2),
              "workers": evaluator.workers, "seed_offset": SEED_OFFSET, "environment": envinfo.stack(
                  device, conv_impl=resolve_conv_impl(cfg.network.conv_impl, device), task=cfg.task)}
    if checkpoint == TOP:
        result = {"checkpoint": TOP, "checkpoints": rows, **common, **top_result(rows),
                  "logged_top5": scoring.score(rundir.evaluations(run_dir), "top5")}
    else:
        result = {**rows[0], **common}
    store.atomic_write_json(rundir.reeval_file(run_dir, checkpoint), result)
    return result
