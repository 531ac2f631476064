"""The omp-bench command line: thin wrappers that parse, call one library function and render with rich."""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.table import Table

from .errors import UserError

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Train, evaluate and compare one-step generative robot policies from 3D point clouds.")
list_app = typer.Typer(no_args_is_help=True, help="List tasks, suites or methods.")
app.add_typer(list_app, name="list")
console = Console()
RESULTS = Path("results/runs")


def default_run_dir(cfg) -> Path:
    return RESULTS / "single" / cfg.method / cfg.task / f"seed{cfg.seed}"


@app.command()
def train(method: str = typer.Option(..., help="Method name (omp-bench list methods)."),
          task: str = typer.Option(..., help="Task name, e.g. metaworld-reach (omp-bench list tasks)."),
          seed: int = typer.Option(0, help="Run seed (the paper uses 0, 10, 20)."),
          profile: str = typer.Option("quick", help="Protocol profile: paper, quick or smoke."),
          out: Optional[Path] = typer.Option(None, help="Run folder (default results/runs/single/METHOD/TASK/seedK)."),
          dataset: Optional[Path] = typer.Option(None, help="Train on this reference-layout zarr dataset."),
          device: Optional[str] = typer.Option(None, help="cuda, cpu, cuda:1 ... (default: cuda if available)."),
          set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a setting: section.key=value."),
          quiet: bool = typer.Option(False, help="No progress bar.")):
    """Train one run (resumes when its folder already has a checkpoint)."""
    from . import config, train as train_mod

    overrides = config.parse_set(set_)
    if dataset is not None:
        overrides = config.deep_update(overrides, {"data": {"dataset": str(dataset)}})
    if device is not None:
        overrides = config.deep_update(overrides, {"train": {"device": device}})
    cfg = config.resolve(method, task, seed, profile, overrides)
    run_dir = out or default_run_dir(cfg)
    console.print(f"run folder [bold]{run_dir}[/]  config {cfg.config_hash()}  epochs {cfg.epochs}")
    status = train_mod.run(cfg, run_dir, show_progress=not quiet)
    from .store import read_jsonl

    evals = read_jsonl(Path(run_dir) / "eval.jsonl")
    _print_curve(evals)
    console.print(f"done: best success {status.get('best_success', 0):.0%} over {len(evals)} evaluations "
                  f"of {cfg.eval.episodes} seeded episodes ({run_dir}/eval.jsonl)")


def _print_curve(evals: list[dict]) -> None:
    table = Table(title="evaluations (EMA model)")
    for col in ("epoch", "step", "success", "episodes", "seconds"):
        table.add_column(col, justify="right")
    for r in evals:
        table.add_row(str(r["epoch"]), str(r["step"]), f"{r['success_rate']:.0%}", str(r["episodes"]),
                      f"{r.get('eval_seconds', 0):.0f}")
    console.print(table)


@app.command()
def demos(task: Optional[str] = typer.Option(None, help="One task, e.g. metaworld-reach."),
          episodes: int = typer.Option(10, help="Accepted episodes to keep."),
          points: int = typer.Option(1024, help="Points per stored cloud."),
          seed: int = typer.Option(0, help="Seed of the first episode."),
          out: Optional[Path] = typer.Option(None, help="Write here instead of the cache.")):
    """Generate (or find cached) expert demonstrations in the reference zarr layout."""
    from .data import demos as demos_mod

    if task is None:
        raise UserError("give --task (e.g. metaworld-reach)")
    settings = demos_mod.DemoSettings(task=task, episodes=episodes, points=points, seed=seed)
    from . import tasks

    tasks.get(task)
    with console.status(f"rolling out the expert on {task} ..."):
        if out is not None:
            info = demos_mod.generate(settings, out)
            path = out
        else:
            path = demos_mod.ensure(settings)
            info = None
    console.print(f"dataset: [bold]{path}[/]" + (f" (seeds {info['episode_seeds']})" if info else ""))


@list_app.command("methods")
def list_methods():
    """The registered methods with their NFE."""
    from . import methods

    table = Table(title="methods")
    for col in ("method", "NFE", "description"):
        table.add_column(col)
    for name, spec in methods.REGISTRY.items():
        table.add_row(name, str(spec.nfe), spec.description)
    console.print(table)


@list_app.command("tasks")
def list_tasks():
    """Every task with its family and difficulty group."""
    from . import tasks

    table = Table(title="tasks")
    for col in ("task", "family", "group", "in paper"):
        table.add_column(col)
    for spec in tasks.registry().values():
        table.add_row(spec.name, spec.family, spec.group, "yes" if spec.in_paper else "")
    console.print(table)


def main() -> None:
    try:
        app(standalone_mode=True)
    except UserError as exc:
        Console(stderr=True).print(f"[red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        Console(stderr=True).print("interrupted; run the same command again to resume")
        sys.exit(130)


if __name__ == "__main__":
    main()
