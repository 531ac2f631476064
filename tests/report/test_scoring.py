import json

import pytest

from omp_bench.report import scoring
from omp_bench.core import store
from omp_bench.core.errors import UserError


def log(*rates, start=0, every=200):
    return [{"epoch": start + i * every, "step": i * 10, "success_rate": r, "episodes": 20}
            for i, r in enumerate(rates)]


RATES = [0.1, 0.5, 0.3, 0.9, 0.7, 0.2, 0.6, 0.4]  # epochs 0, 200, ..., 1400


@pytest.mark.parametrize("name, expected", [
    ("top5", (0.9 + 0.7 + 0.6 + 0.5 + 0.4) / 5),
    ("top1", 0.9),
    ("top-3", (0.9 + 0.7 + 0.6) / 3),
    ("max", 0.9),
    ("last", 0.4),
    ("last-3", (0.2 + 0.6 + 0.4) / 3),
    ("last-1", 0.4),
    ("LAST-2", 0.5),
])
def test_each_score_on_a_hand_made_log(name, expected):
    assert scoring.score(log(*RATES), name) == pytest.approx(expected)


def test_fewer_evaluations_than_k_average_all_of_them():
    evals = log(0.2, 0.8, 0.5)
    assert scoring.score(evals, "top5") == pytest.approx(0.5)
    assert scoring.score(evals, "last-10") == pytest.approx(0.5)
    assert scoring.score(log(0.3), "top5") == pytest.approx(0.3)


def test_scores_follow_epoch_order_not_line_order_and_count_an_epoch_once():
    evals = log(*RATES)
    shuffled = [evals[i] for i in (3, 0, 7, 1, 5, 2, 6, 4)]
    assert scoring.score(shuffled, "last") == pytest.approx(0.4)  # epoch 1400
    assert scoring.score(shuffled, "last-3") == pytest.approx((0.2 + 0.6 + 0.4) / 3)
    repeated = evals + [dict(evals[3], success_rate=0.0)]  # epoch 600 written twice: the later line counts
    assert scoring.score(repeated, "max") == pytest.approx(0.7)
    assert scoring.score(repeated, "top5") == pytest.approx((0.7 + 0.6 + 0.5 + 0.4 + 0.3) / 5)


@pytest.mark.parametrize("name, expected", [
    # (score, successes, episodes) of RATES at 20 episodes an evaluation: the evaluations each score averages
    ("top5", ((0.9 + 0.7 + 0.6 + 0.5 + 0.4) / 5, 18 + 14 + 12 + 10 + 8, 100)),
    ("top-2", ((0.9 + 0.7) / 2, 18 + 14, 40)),
    ("max", (0.9, 18, 20)),
    ("last", (0.4, 8, 20)),
    ("last-3", ((0.2 + 0.6 + 0.4) / 3, 4 + 12 + 8, 60)),
])
def test_the_episodes_behind_a_score_are_those_of_the_evaluations_it_averages(tmp_path, name, expected):
    score, successes, episodes = scoring.score_with_episodes(tmp_path, log(*RATES), name)
    assert (score, successes, episodes) == pytest.approx(expected)


def test_top5_reeval_score_is_the_mean_of_the_reevaluated_checkpoints(tmp_path):
    from omp_bench.core import rundir

    assert scoring.score_with_episodes(tmp_path, log(*RATES), "top5-reeval") == (None, 0.0, 0)  # not re-evaluated
    # five checkpoints, 4 episodes each: 4, 3, 2.5 (an Adroit half success), 1 and 0 successes
    store.atomic_write_json(rundir.reeval_file(tmp_path, "top5"), {
        "checkpoints": [{"success_rate": r} for r in (1.0, 0.75, 0.625, 0.25, 0.0)],
        "successes": 10.5, "episodes_total": 20})
    score, successes, episodes = scoring.score_with_episodes(tmp_path, log(*RATES), "top5-reeval")
    assert (score, successes, episodes) == pytest.approx((10.5 / 20, 10.5, 20))


def test_empty_log_has_no_score():
    assert scoring.score([], "top5") is None


@pytest.mark.parametrize("bad", ["top", "best", "last-0", "top0", "last3", "mean", ""])
def test_unknown_score_names_are_user_errors_that_list_the_allowed(bad):
    with pytest.raises(UserError, match="allowed: top5"):
        scoring.score(log(0.5), bad)
    with pytest.raises(UserError):
        scoring.score([], bad)  # refused even before there is anything to score


def test_truncated_last_line_of_a_killed_writer_is_skipped(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for rec in log(0.1, 0.5, 0.3):
        store.append_jsonl(run / "eval.jsonl", rec)
    partial = json.dumps(log(0.9, start=600)[0])[:25]  # a kill -9 mid-write
    with open(run / "eval.jsonl", "a") as f:
        f.write(partial)
    assert scoring.score_run(run, "top5") == pytest.approx(0.3)
    assert scoring.score_run(run, "last") == pytest.approx(0.3)
    assert scoring.score_run(run, "max") == pytest.approx(0.5)
    assert scoring.score_run(tmp_path / "no-such-run", "top5") is None
