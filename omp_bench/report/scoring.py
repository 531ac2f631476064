"""A run's score, computed after the fact from its evaluation log (eval.jsonl) only, so it survives resumes.

Scores (success rates in [0, 1]):
- ``top5`` (the paper's): the mean of the 5 highest evaluation success rates over training; ``topK`` likewise;
  a log with fewer than K evaluations gives the mean of all of them.
- ``max``: the highest evaluation success rate.
- ``last``: the final evaluation's success rate.
- ``last-K``: the mean of the last K evaluations (all of them when fewer).

The log is ordered by epoch and, should an epoch appear twice (a log edited by hand, or copied together from two
attempts), its last line counts once: a score is a function of the evaluations, not of how the file was written.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

from omp_bench.core.errors import UserError
from omp_bench.core.store import read_jsonl

_TOP = re.compile(r"top-?(\d+)$")
_LAST_K = re.compile(r"last-(\d+)$")


def _top(k: int) -> Callable[[list[float]], float]:
    return lambda rates: sum(sorted(rates, reverse=True)[:k]) / min(k, len(rates))


def _last(k: int) -> Callable[[list[float]], float]:
    return lambda rates: sum(rates[-k:]) / min(k, len(rates))


def scorer(name: str) -> Callable[[list[float]], float]:
    """The score function for a name (rates in epoch order -> score); UserError for an unknown name."""
    name = name.strip().lower()
    if name == "max":
        return max
    if name == "last":
        return _last(1)
    for pattern, make in ((_TOP, _top), (_LAST_K, _last)):
        m = pattern.match(name)
        if m and int(m.group(1)) >= 1:
            return make(int(m.group(1)))
    raise UserError(f"unknown score {name!r}; allowed: top5 (or topK), max, last, last-K (e.g. last-3)")


def success_rates(evals: list[dict]) -> list[float]:
    """The success rates of an evaluation log in epoch order, one per epoch (the last line of a repeated one)."""
    by_epoch = {int(r["epoch"]): float(r["success_rate"]) for r in evals}
    return [by_epoch[e] for e in sorted(by_epoch)]


def score(evals: list[dict], name: str = "top5") -> float | None:
    """The named score of an evaluation log; None when the log holds no evaluation yet."""
    fn = scorer(name)  # validate the name even for an empty log
    rates = success_rates(evals)
    return fn(rates) if rates else None


def score_run(run_dir: Path, name: str = "top5") -> float | None:
    """The named score of a run folder's eval.jsonl (a truncated last line, from a killed writer, is skipped)."""
    return score(read_jsonl(Path(run_dir) / "eval.jsonl"), name)
