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


def _methods_arg(value: str) -> list[str]:
    from . import methods

    names = methods.names() if value == "all" else [m.strip() for m in value.split(",") if m.strip()]
    for name in names:
        methods.get(name)
    return names


def _ints(value: str) -> list[int]:
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"expected a comma-separated list of integers, got {value!r}") from None


@app.command("profile-memory")
def profile_memory(methods_: str = typer.Option("omp-jvp,omp-dde,mp1", "--methods", help="Methods, or 'all'."),
                   task: str = typer.Option("adroit-hammer", help="Task whose action/state sizes are used."),
                   horizons: str = typer.Option("4,16", help="Prediction horizons."),
                   points: str = typer.Option("512,1024", help="Points per cloud."),
                   batch: int = typer.Option(128, help="Batch size."),
                   profile: str = typer.Option("paper", help="Profile whose network is measured."),
                   jvp_modes: str = typer.Option("forward,mp1", help="JVP forms for JVP methods: forward, mp1."),
                   device: str = typer.Option("auto", help="cuda, cpu, ..."),
                   out: Path = typer.Option(Path("results/bench/memory.json"), help="JSON for `table --memory`.")):
    """Training memory of one step per configuration, each in a fresh subprocess."""
    from . import envinfo, methods, profiling, tasks

    tasks.get(task)
    dev = envinfo.resolve_device(device)
    modes = [m.strip() for m in jvp_modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("forward", "mp1"):
            raise UserError(f"unknown jvp mode {m!r}; allowed: forward, mp1")
    rows = []
    for method in _methods_arg(methods_):
        is_jvp = methods.get(method).objective_settings({}).get("derivative") == "jvp"
        for mode in (modes if is_jvp else [None]):
            over = {"objective": {"jvp_mode": mode}} if mode else None
            for h in _ints(horizons):
                for p in _ints(points):
                    with console.status(f"{method} {mode or ''} horizon {h} points {p} ..."):
                        r = profiling.memory_in_subprocess(method, task, h, p, batch, profile, dev, over)
                    if mode:
                        r.method = f"{method} ({mode} JVP)"
                    rows.append(r)
    head = profiling.header(dev, batch=batch)
    head.update(profile=profile, task=task)
    profiling.save_json(out, head, rows)
    cols = [("method", "method"), ("horizon", "horizon"), ("points", "points"), ("params_m", "params (M)"),
            ("saved_for_backward_mb", "saved for backward (MB)"),
            ("peak_allocated_mb" if dev.startswith("cuda") else "peak_rss_above_baseline_mb",
             "peak allocated (MB)" if dev.startswith("cuda") else "peak RSS above baseline (MB)"),
            ("step_seconds", "step (s)")]
    from dataclasses import asdict

    md = profiling.markdown(head, [asdict(r) for r in rows], cols)
    from .store import atomic_write_text

    atomic_write_text(out.with_suffix(".md"), md)
    print(md)
    console.print(f"wrote {out} and {out.with_suffix('.md')}")


@app.command("profile-latency")
def profile_latency(methods_: str = typer.Option("all", "--methods", help="Methods, or 'all'."),
                    task: str = typer.Option("metaworld-reach", help="Task whose sizes are used."),
                    profile: str = typer.Option("paper", help="Profile whose network is measured."),
                    calls: int = typer.Option(50, help="Timed calls per method (after warm-up)."),
                    warmup: int = typer.Option(10, help="Warm-up calls."),
                    compile_: bool = typer.Option(False, "--compile", help="torch.compile the UNet."),
                    device: str = typer.Option("auto", help="cuda, cpu, ..."),
                    out: Path = typer.Option(Path("results/bench/latency.json"), help="JSON output.")):
    """Time to produce one action chunk at batch 1: median and p90, encoder and sampler, control frequency."""
    from dataclasses import asdict

    from . import envinfo, profiling, tasks
    from .store import atomic_write_text

    tasks.get(task)
    dev = envinfo.resolve_device(device)
    rows = []
    for method in _methods_arg(methods_):
        with console.status(f"timing {method} ..."):
            rows.append(profiling.measure_latency(method, task, profile, dev, calls, warmup, compile_))
    head = profiling.header(dev, batch=1, compiled=compile_)
    head.update(profile=profile, calls=calls, warmup=warmup)
    profiling.save_json(out, head, rows)
    cols = [("method", "method"), ("nfe", "NFE"), ("params_m", "params (M)"), ("median_ms", "median (ms)"),
            ("p90_ms", "p90 (ms)"), ("encoder_ms", "encoder (ms)"), ("sampler_ms", "sampler (ms)"),
            ("single_forward_ms", "one UNet forward (ms)"), ("chunk_hz", "chunks/s"), ("actions_hz", "actions/s")]
    md = profiling.markdown(head, [asdict(r) for r in rows], cols)
    atomic_write_text(out.with_suffix(".md"), md)
    print(md)


@app.command("profile-train-step")
def profile_train_step(method: str = typer.Option("omp-dde", help="Method."),
                       profiles: str = typer.Option("paper,quick", help="Profiles whose networks are timed."),
                       batch: int = typer.Option(128, help="Batch size."),
                       points: int = typer.Option(512, help="Points per cloud."),
                       steps: int = typer.Option(3, help="Timed steps per configuration."),
                       out: Path = typer.Option(Path("results/bench/train_step.md"), help="Markdown output.")):
    """Training-step time with nn.Conv1d against the unfold form, side by side in one process."""
    from dataclasses import asdict

    from . import profiling
    from .store import atomic_write_text

    rows = []
    for prof in [p.strip() for p in profiles.split(",") if p.strip()]:
        for impl in ("torch", "unfold"):
            with console.status(f"{prof} {impl} ..."):
                rows.append(asdict(profiling.measure_train_step(method, "metaworld-reach", prof, impl, batch,
                                                                points, steps)))
    head = profiling.header("cpu", batch=batch)
    head.update(method=method, points=points)
    md = profiling.markdown(head, rows, [("network", "network"), ("conv_impl", "conv"), ("params_m", "params (M)"),
                                         ("step_seconds", "step (s)"), ("encoder_share", "encoder share")])
    atomic_write_text(out, md)
    print(md)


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
