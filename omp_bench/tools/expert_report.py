"""How good are the experts? Seeded expert rollouts per task -> a Markdown table in docs/experts.md.

Episode i uses seed `seed + i`, the same seeds the demo writer tries first, so "accepted" says how many of the
first N demo episodes pass the family's success filter (Meta-World >= 5 success steps, Adroit >= 10).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omp_bench.envs import tasks
from omp_bench.core.store import atomic_write_text

BEGIN, END = "<!-- expert-report:begin -->", "<!-- expert-report:end -->"
REPORT_POINTS = 64  # the experts act on the full state; a small cloud keeps FPS cheap while still rendering


@dataclass(frozen=True)
class ExpertStats:
    task: str
    episodes: int
    success_rate: float  # by the family's default success rule (Meta-World any step, Adroit end of episode)
    any_step_rate: float
    mean_success_steps: float
    accepted: int  # episodes that pass the demo filter
    seconds_per_episode: float


def all_task_names() -> list[str]:
    """Every registered task: the 50 Meta-World tasks and the 3 Adroit ones."""
    return list(tasks.registry())


def measure(task: str, episodes: int, seed: int = 0, episode_length: int = 200) -> ExpertStats:
    from omp_bench.core.config import EnvConfig
    from omp_bench.data.demos import FAMILY_MIN_SUCCESS

    spec = tasks.get(task)
    env = tasks.make_env(task, EnvConfig(episode_length=episode_length), n_points=REPORT_POINTS)
    rule, anyrule, steps = [], [], []
    t0 = time.time()
    try:
        for s in range(seed, seed + episodes):
            env.reset(s)
            flags = [env.step(env.expert_action()).success for _ in range(env.episode_length)]
            rule.append(env.episode_success(flags))
            anyrule.append(float(any(flags)))
            steps.append(sum(flags))
    finally:
        env.close()
    return ExpertStats(task, episodes, float(np.mean(rule)), float(np.mean(anyrule)), float(np.mean(steps)),
                       sum(n >= FAMILY_MIN_SUCCESS[spec.family] for n in steps),
                       (time.time() - t0) / max(episodes, 1))


def markdown_table(rows: list[ExpertStats]) -> str:
    lines = ["| task | episodes | success rate | any-step success | mean success steps | accepted by filter "
             "| s / episode |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.task} | {r.episodes} | {r.success_rate:.0%} | {r.any_step_rate:.0%} | "
                     f"{r.mean_success_steps:.1f} | {r.accepted}/{r.episodes} | {r.seconds_per_episode:.1f} |")
    return "\n".join(lines)


def write_report(rows: list[ExpertStats], doc: Path, note: str = "") -> None:
    """Put the table between the report markers of `doc` (appended with the markers when they are missing)."""
    block = f"{BEGIN}\n{note.strip()}\n\n{markdown_table(rows)}\n{END}" if note else \
        f"{BEGIN}\n{markdown_table(rows)}\n{END}"
    doc = Path(doc)
    text = doc.read_text() if doc.exists() else "# Experts\n"
    if BEGIN in text and END in text and text.index(BEGIN) < text.index(END):
        text = text[: text.index(BEGIN)] + block + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n## Expert success\n\n" + block + "\n"
    atomic_write_text(doc, text)
