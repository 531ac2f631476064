"""A run's score, computed after the fact from its evaluation log (eval.jsonl) only, so it survives resumes.

Scores (success rates in [0, 1]):
- ``top5`` (the paper's): the mean of the 5 highest evaluation success rates over training; ``topK`` likewise;
  a log with fewer than K evaluations gives the mean of all of them.
- ``max``: the highest evaluation success rate.
- ``last``: the final evaluation's success rate.
- ``last-K``: the mean of the last K evaluations (all of them when fewer).
- ``top5-reeval``: the mean success of the run's top-5 checkpoints, each re-evaluated on fresh seeds
  (`omp-bench reeval --checkpoint top5`, RUN/reeval-top5.json): the top-5 without selecting on the very sample
  that is scored. A run not yet re-evaluated has no score.

The log is ordered by epoch and, should an epoch appear twice (a log edited by hand, or copied together from two
attempts), its last line counts once: a score is a function of the evaluations, not of how the file was written.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, TypeVar

from omp_bench.core.errors import UserError
from omp_bench.core import rundir
from omp_bench.core.store import read_json_or_empty

_TOP = re.compile(r"top-?(\d+)$")
_LAST_K = re.compile(r"last-(\d+)$")
REEVAL_SCORES = {"top5-reeval": "top5"}  # score -> the re-evaluation it reads (reeval-top5.json)

T = TypeVar("T")


def _choice(name: str) -> Callable[[list[T], Callable[[T], float]], list[T]]:
    """Which evaluations a score averages: (evaluations in epoch order, how to read one's success rate) -> the
    chosen ones. One choice serves the score (on rates) and the episodes behind it (on eval.jsonl records)."""
    if name == "max":
        return lambda items, rate: [max(items, key=rate)]
    if name == "last":
        return lambda items, rate: items[-1:]
    for pattern, pick in ((_TOP, lambda k: lambda items, rate: sorted(items, key=rate, reverse=True)[:k]),
                          (_LAST_K, lambda k: lambda items, rate: items[-k:])):
        m = pattern.match(name)
        if m and int(m.group(1)) >= 1:
            return pick(int(m.group(1)))
    raise _unknown_score(name)


def _unknown_score(name: str) -> UserError:
    return UserError(f"unknown score {name!r}; allowed: top5 (or topK), max, last, last-K (e.g. last-3), "
                     f"{', '.join(REEVAL_SCORES)}")


def _mean(rates: list[float]) -> float:
    return sum(rates) / len(rates)


def scorer(name: str) -> Callable[[list[float]], float]:
    """The score function for a name (rates in epoch order -> score); UserError for an unknown name."""
    name = name.strip().lower()
    if name in REEVAL_SCORES:
        return _mean  # the mean of the re-evaluated checkpoints
    choose = _choice(name)
    return lambda rates: _mean(choose(rates, float))


def success_rates(evals: list[dict]) -> list[float]:
    """The success rates of an evaluation log in epoch order, one per epoch (the last line of a repeated one)."""
    by_epoch = {int(r["epoch"]): float(r["success_rate"]) for r in evals}
    return [by_epoch[e] for e in sorted(by_epoch)]


def score(evals: list[dict], name: str = "top5") -> float | None:
    """The named score of an evaluation log; None when the log holds no evaluation yet."""
    fn = scorer(name)  # validate the name even for an empty log
    rates = success_rates(evals)
    return fn(rates) if rates else None


def score_with_episodes(run_dir: Path, evals: list[dict], name: str = "top5") -> tuple[float | None, float, int]:
    """(score, successes, episodes): the score of a run folder and the episodes behind it, pooled over the
    evaluations the score averages (for a Wilson interval of one run). A re-evaluation score reads its JSON."""
    name = name.strip().lower()
    scorer(name)
    if name in REEVAL_SCORES:
        path = rundir.reeval_file(run_dir, REEVAL_SCORES[name])
        if not path.exists():
            return None, 0.0, 0
        data = read_json_or_empty(path)
        rates = [c["success_rate"] for c in data.get("checkpoints", [])]
        return (scorer(name)(rates) if rates else None), float(data.get("successes", 0)), int(
            data.get("episodes_total", 0))
    by_epoch = {int(r["epoch"]): r for r in evals}
    records = [by_epoch[e] for e in sorted(by_epoch)]
    if not records:
        return None, 0.0, 0
    chosen = _choice(name)(records, lambda r: float(r["success_rate"]))
    successes = sum(float(r.get("successes", r["success_rate"] * r.get("episodes", 0))) for r in chosen)
    return (_mean([float(r["success_rate"]) for r in chosen]), successes,
            sum(int(r.get("episodes", 0)) for r in chosen))


def score_run(run_dir: Path, name: str = "top5") -> float | None:
    """The named score of a run folder (a truncated last line of eval.jsonl, from a killed writer, is skipped)."""
    return score_with_episodes(run_dir, rundir.evaluations(run_dir), name)[0]


def wilson_interval(successes: float, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a run's success rate over its episodes (scipy); a fractional count (Adroit's
    half successes) is rounded to the nearest episode. Here, not in stats.py, because tables.py needs it and
    stats.py builds on tables.py."""
    from scipy.stats import binomtest

    if episodes < 1:
        raise ValueError("a Wilson interval needs at least one episode")
    k = int(round(successes))
    ci = binomtest(k, episodes).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)
