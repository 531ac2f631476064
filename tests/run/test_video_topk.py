"""Rollout videos from a real rendered episode, read back from the MP4; the top-k checkpoints of a real (smoke)
run, kept by success with ties to the later epoch, re-evaluated on fresh seeds and scored as top5-reeval."""
import gc
import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from omp_bench.core import config, rundir, store
from omp_bench.core.errors import UserError
from omp_bench.run import topk, video

EPISODE = 12  # environment steps: a short real episode keeps the test quick


def smoke_cfg(dataset, seed=0, **sections):
    over = {"data": {"dataset": str(dataset)}, "env": {"episode_length": EPISODE}, "eval": {"episodes": 1}}
    for k, v in sections.items():
        over[k] = {**over.get(k, {}), **v}
    return config.resolve("omp-dde", "metaworld-drawer-close", seed, "smoke", over)


@pytest.mark.slow
def test_video_of_a_real_episode_reads_back_with_its_frames_size_and_colour(tmp_path, smoke_dataset):
    from omp_bench.model.policy import build_policy
    from omp_bench.run.evaluate import Evaluator

    cfg = smoke_cfg(smoke_dataset)
    policy = build_policy(cfg, 4, 9, "cpu")  # untrained: the video shows whatever it does
    evaluator = Evaluator(cfg, "cpu")
    try:
        rec = evaluator.evaluate(policy, [1000000, 1000001], videos=1,
                                 video_path=lambda s: tmp_path / f"seed{s}.mp4", label="omp-dde")
    finally:
        evaluator.close()
    assert rec["videos"] == [str(tmp_path / "seed1000000.mp4")] and not (tmp_path / "seed1000001.mp4").exists()
    frames = iio.imread(tmp_path / "seed1000000.mp4")
    assert frames.shape == (EPISODE + 1, video.FRAME_SIZE, video.FRAME_SIZE, 3)  # reset + one per step
    middle = frames[:, 60:-40, 40:-40].astype(int)  # the camera image, away from text and border
    assert middle.std() > 10 and np.abs(middle[..., 0] - middle[..., 2]).mean() > 3  # a colour scene, not grey
    border = frames[:, 1, video.FRAME_SIZE // 2].astype(int)  # the top edge's middle pixel, frame by frame
    yellow = (border[:, 0] > 180) & (border[:, 1] > 150) & (border[:, 2] < 110)
    # smoke horizon: a new chunk of 3 actions every 3 steps -> frames 1, 4, 7, 10 start a chunk (frame 0: reset)
    assert list(np.flatnonzero(yellow)) == [1, 4, 7, 10]
    bottom = frames[:, -8, video.FRAME_SIZE // 2].astype(int)  # the success badge: red until success
    assert (bottom[:, 0] > bottom[:, 1]).all() == (rec["per_episode"][0] == 0)


def test_write_mp4_failing_mid_write_leaves_the_old_file_or_none(tmp_path):
    """A frame of another size in the middle: ffmpeg has started writing when imageio refuses it. The video that
    was there is untouched, a new one does not appear, and no temp file is left (one was, written by an ffmpeg
    still running after the temp file had been removed)."""
    good = [np.full((64, 64, 3), 40 * i, np.uint8) for i in range(4)]
    broken = good[:2] + [np.zeros((32, 32, 3), np.uint8)] + good[2:]
    old = video.write_mp4(good, tmp_path / "old.mp4")
    before = old.read_bytes()
    for path in (old, tmp_path / "new.mp4"):
        with pytest.raises(ValueError, match="same size"):
            video.write_mp4(broken, path)
    gc.collect()  # a writer left open is closed now, and its ffmpeg finishes the file it was writing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mp4"] and old.read_bytes() == before
    assert iio.imread(old).shape == (4, 64, 64, 3)
    with pytest.raises(ValueError, match="at least one frame"):
        video.write_mp4([], tmp_path / "none.mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mp4"]


def write_evals(run_dir, rates):
    store.rewrite_jsonl(rundir.eval_log(run_dir), [{"epoch": e, "success_rate": r} for e, r in rates])


def test_top_k_keeps_the_best_and_the_later_epoch_on_ties(tmp_path):
    state = {"w": torch.zeros(2)}
    log = []
    for epoch, rate, kept in [(0, 0.2, True), (1, 0.5, True), (2, 0.5, True), (3, 0.1, False), (4, 0.5, True),
                              (5, 0.9, True)]:
        log.append((epoch, rate))
        write_evals(tmp_path, log)
        assert topk.offer(tmp_path, 3, epoch, rate, state) is kept, epoch
    assert sorted(rundir.top_checkpoints(tmp_path)) == [2, 4, 5]  # 0.9, then the two latest 0.5s
    assert topk.ranked(tmp_path) == [(0.9, 5), (0.5, 4), (0.5, 2)]
    # a resumed run that repeats epoch 5 (its log line was dropped) overwrites the file, the set stays the same
    write_evals(tmp_path, log[:-1])
    assert topk.ranked(tmp_path)[-1] == (-1.0, 5)  # a file without its evaluation line ranks last
    write_evals(tmp_path, log)
    assert topk.offer(tmp_path, 3, 5, 0.9, state) and sorted(rundir.top_checkpoints(tmp_path)) == [2, 4, 5]
    assert not topk.offer(tmp_path, 0, 6, 1.0, state)  # keep_top_k=0 keeps none


@pytest.mark.slow
def test_top5_checkpoints_reevaluated_on_fresh_seeds_and_scored(tmp_path, smoke_dataset):
    from typer.testing import CliRunner

    from omp_bench.cli import app
    from omp_bench.run import train

    cfg = smoke_cfg(smoke_dataset, seed=1, train={"epochs": 5, "eval_every": 1, "keep_top_k": 5},
                    eval={"video_episodes": 1})
    run_dir = tmp_path / "exp" / "omp-dde" / "metaworld-drawer-close" / "seed1"
    train.train_run(cfg, run_dir, show_progress=False)
    evals = rundir.evaluations(run_dir)
    assert len(evals) == 6 and len(rundir.top_checkpoints(run_dir)) == 5
    # eval.video_episodes=1: each training evaluation's first episode, named by epoch and seed, listed in its line
    assert [r["videos"] for r in evals] == [[str(rundir.eval_video_file(run_dir, e, r["seeds"][0]))]
                                            for e, r in zip(range(6), evals)]
    assert all(Path(r["videos"][0]).exists() for r in evals)
    assert set(rundir.top_checkpoints(run_dir)) == {e for _, e in topk.ranked(run_dir)}
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "--run", str(run_dir), "--episodes", "2", "--checkpoint", "top5",
                              "--video", "1"])
    assert res.exit_code == 0, res.output
    out = json.loads(rundir.reeval_file(run_dir, "top5").read_text())
    assert len(out["checkpoints"]) == 5 and out["episodes"] == 2
    assert not {s for r in evals for s in r["seeds"]} & set(out["seeds"])  # fresh seeds
    assert [c["checkpoint_epoch"] for c in out["checkpoints"]] == [e for _, e in topk.ranked(run_dir)]
    per_episode = [c["per_episode"] for c in out["checkpoints"]]  # what reeval.top_result summed (tested below)
    assert out["successes"] == sum(map(sum, per_episode)) and out["episodes_total"] == 10
    assert out["logged_top5"] == pytest.approx(sum(sorted((r["success_rate"] for r in evals), reverse=True)[:5]) / 5)
    mp4s = sorted(run_dir.glob("reeval-top5-epoch*-seed*.mp4"))
    assert len(mp4s) == 5 and iio.imread(mp4s[0]).shape[0] == EPISODE + 1
    table = runner.invoke(app, ["table", "--results", str(tmp_path), "--experiment", "exp", "--per-task",
                                "--score", "top5-reeval"])
    assert table.exit_code == 0, table.output
    assert f"{100 * out['success_rate']:.1f} [" in table.output and "(n=1, 10 ep.)" in table.output


def test_top5_reevaluation_summary_against_hand_values():
    from omp_bench.run import reeval

    episodes = [[1, 1, 1, 1], [1, 1, 0, 1], [1, 0.5, 0, 1], [0, 0, 1, 0], [0, 0, 0, 0]]  # Adroit: a half success
    rows = [reeval.checkpoint_result({"checkpoint_epoch": e}, p) for e, p in zip((9, 7, 3, 8, 1), episodes)]
    assert [r["success_rate"] for r in rows] == [1.0, 0.75, 0.625, 0.25, 0.0]
    assert [r["successes"] for r in rows] == [4.0, 3.0, 2.5, 1.0, 0.0] and rows[2]["checkpoint_epoch"] == 3
    assert reeval.top_result(rows) == {"success_rate": pytest.approx(2.625 / 5), "successes": 10.5,
                                       "episodes_total": 20}


def test_top5_reevaluation_refuses_a_run_with_fewer_kept_checkpoints(tmp_path):
    from omp_bench.run import reeval

    cfg = config.resolve("omp-dde", "metaworld-reach", 0, "smoke")
    rundir.claim(tmp_path, cfg.config_hash(), cfg.to_dict())
    with pytest.raises(UserError, match="keeps 0 top checkpoints"):
        reeval.reevaluate(tmp_path, 2, "top5")
    with pytest.raises(UserError, match="--video must be between 0 and --episodes"):
        reeval.reevaluate(tmp_path, 2, "best", videos=3)


def test_settings_that_only_change_what_is_kept_leave_the_config_hash_alone():
    base = config.resolve("omp-dde", "metaworld-reach", 0, "smoke")
    other = config.resolve("omp-dde", "metaworld-reach", 0, "smoke",
                           {"train": {"keep_top_k": 0}, "eval": {"video_episodes": 2}})
    assert base.config_hash() == other.config_hash()
    assert base.config_hash() != config.resolve("omp-dde", "metaworld-reach", 0, "smoke",
                                                {"eval": {"episodes": 3}}).config_hash()


def test_a_video_goes_to_tensorboard_as_one_t_c_h_w_clip(tmp_path):
    from omp_bench.run.loggers import video_tensor

    frames = [np.full((video.FRAME_SIZE, video.FRAME_SIZE, 3), (40 * i, 200, 10), np.uint8) for i in range(5)]
    path = video.write_mp4(frames, tmp_path / "clip.mp4")
    clip = video_tensor(str(path))
    assert tuple(clip.shape) == (1, 5, 3, video.FRAME_SIZE, video.FRAME_SIZE) and clip.dtype == torch.uint8
    assert abs(int(clip[0, 4, 0].float().mean()) - 160) < 12 and int(clip[0, 4, 1].float().mean()) > 180
