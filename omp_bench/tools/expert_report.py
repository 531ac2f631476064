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
REPORT_POINTS = 64  # Adroit's experts act on the full state; a small cloud keeps FPS cheap while still rendering

# Meta-World v2 on mujoco-py, the references' simulator: the floor its CI held each v2 scripted expert to over 100
# noiseless episodes (Farama-Foundation/Metaworld, tests/metaworld/envs/mujoco/sawyer_xyz/test_scripted_policies.py
# at commit 0087a19, `test_cases_latest_nonoise`; basketball-v2 ran the V1 policy there). A lower bound, not a
# measured rate: the nearest published v2 expert figure (docs/protocol.md, "Meta-World v3, not v2"). The v2 file
# has no v2 entry for coffee-button, coffee-pull, coffee-push, disassemble and peg-unplug-side.
V2_CI_FLOOR = {
    "assembly": 1.0, "basketball": .98, "bin-picking": .98, "box-close": .90, "button-press-topdown": .95,
    "button-press-topdown-wall": .95, "button-press": 1.0, "button-press-wall": .93, "dial-turn": .96,
    "door-close": .99, "door-lock": 1.0, "door-open": .94, "door-unlock": 1.0, "drawer-close": .99,
    "drawer-open": .99, "faucet-close": 1.0, "faucet-open": 1.0, "hammer": 1.0, "hand-insert": .96,
    "handle-press-side": .99, "handle-press": 1.0, "handle-pull": .93, "handle-pull-side": 1.0, "lever-pull": .94,
    "peg-insert-side": .92, "pick-out-of-hole": 1.0, "pick-place": .96, "pick-place-wall": .95,
    "plate-slide-back-side": 1.0, "plate-slide-back": 1.0, "plate-slide-side": 1.0, "plate-slide": 1.0,
    "reach": .99, "reach-wall": .98, "push-back": .97, "push": .97, "push-wall": .97, "shelf-place": .96,
    "soccer": .88, "stick-pull": .96, "stick-push": .98, "sweep-into": .98, "sweep": .99, "window-close": .98,
    "window-open": .94,
}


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
    from omp_bench.data.demos import FAMILY_MIN_SUCCESS

    spec = tasks.get(task)
    env = _expert_env(task, episode_length)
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


def _expert_env(task: str, episode_length: int):
    """The task's env for expert rollouts: Meta-World's experts read the state, so nothing is rendered (the same
    physics and seeds as a rendering env: tests/tools/test_expert_report.py); Adroit's the point-cloud env."""
    from omp_bench.core.config import EnvConfig

    spec = tasks.get(task)
    if spec.family == "metaworld":
        from omp_bench.envs.metaworld import MetaWorldEnv

        return MetaWorldEnv(spec.env_task, episode_length=episode_length, render=False)
    return tasks.make_env(task, EnvConfig(episode_length=episode_length), n_points=REPORT_POINTS)


def v2_floor(task: str) -> str:
    spec = tasks.get(task)
    floor = V2_CI_FLOOR.get(spec.env_task) if spec.family == "metaworld" else None
    return "-" if floor is None else f"{floor:.0%}"


def markdown_table(rows: list[ExpertStats]) -> str:
    lines = ["| task | episodes | success rate | any-step success | mean success steps | accepted by filter "
             "| s / episode | v2 CI floor |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.task} | {r.episodes} | {r.success_rate:.0%} | {r.any_step_rate:.0%} | "
                     f"{r.mean_success_steps:.1f} | {r.accepted}/{r.episodes} | {r.seconds_per_episode:.2f} | "
                     f"{v2_floor(r.task)} |")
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
