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

from omp_bench.core import preflight, rundir
from omp_bench.core.errors import UserError
from omp_bench.run import stopping

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Train, evaluate and compare one-step generative robot policies from 3D point clouds.")
list_app = typer.Typer(no_args_is_help=True, help="List tasks, suites or methods.")
app.add_typer(list_app, name="list")
prelim_app = typer.Typer(no_args_is_help=True, help="The paper's preliminary experiments (docs/prelim.md).")
app.add_typer(prelim_app, name="prelim")
experts_app = typer.Typer(no_args_is_help=True, help="Install and measure the expert policies.")
app.add_typer(experts_app, name="experts")
data_app = typer.Typer(no_args_is_help=True, help="Datasets in the reference zarr layout: convert, check "
                       "(docs/data.md).")
app.add_typer(data_app, name="data")
bench_app = typer.Typer(no_args_is_help=True, help="Performance: training memory, inference latency, training-step "
                        "time, derivative forms (docs/results.md).")
app.add_typer(bench_app, name="bench")
console = Console()
RESULTS = rundir.DEFAULT_RESULTS
LOGGER_HELP = ("Also log to an experiment tracker, fed from train.jsonl and eval.jsonl (repeatable): tensorboard "
               "(RUN/tensorboard) or wandb (RUN/wandb, offline unless WANDB_MODE says otherwise).")


def default_run_dir(cfg) -> Path:
    return rundir.single_run_dir(RESULTS, cfg.method, cfg.task, cfg.seed)


@app.command()
def train(method: str = typer.Option(..., help="Method name (omp-bench list methods), or module:Class of an "
                                      "Objective subclass."),
          task: Optional[str] = typer.Option(None, help="Task name, e.g. metaworld-reach (omp-bench list tasks); "
                                             "with --dataset and --no-eval any name for the run's folder "
                                             "(default: the dataset's)."),
          seed: int = typer.Option(0, help="Run seed (the paper uses 0, 10, 20)."),
          profile: str = typer.Option("quick", help="Protocol profile (omp-bench list profiles): paper, quick, "
                                      "smoke, or the path of a YAML file."),
          out: Optional[Path] = typer.Option(None, help="Run folder (default results/runs/single/METHOD/TASK/seedK)."),
          dataset: Optional[Path] = typer.Option(None, help="Train on this reference-layout zarr dataset."),
          expert: Optional[str] = typer.Option(None, help="Demos from this expert, module:function (observation "
                                               "dict -> action): data.expert, for a plugin task (docs/tasks.md)."),
          device: Optional[str] = typer.Option(None, help="cuda, cpu, cuda:1 ... (default: cuda if available)."),
          set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a setting: section.key=value."),
          no_eval: bool = typer.Option(False, "--no-eval", help="Never evaluate (eval.enabled=false): a dataset "
                                       "without a simulator (docs/data.md)."),
          logger: Optional[List[str]] = typer.Option(None, "--logger", help=LOGGER_HELP),
          quiet: bool = typer.Option(False, help="No progress bar.")):
    """Train one run (resumes when its folder already has a checkpoint)."""
    from omp_bench.core import config
    from omp_bench.run import loggers

    names = loggers.check(logger)

    task, overrides = _dataset_run(config.parse_set(set_), task, dataset, no_eval)
    if expert is not None:
        overrides = config.deep_update(overrides, {"data": {"expert": expert}})
    if device is not None:
        overrides = config.deep_update(overrides, {"train": {"device": device}})
    cfg = config.resolve(method, task, seed, profile, overrides)
    run_dir = out or default_run_dir(cfg)
    preflight.run_inputs(cfg, run_dir)  # refused here, before torch and the simulator load: nothing is written
    from omp_bench.run import train as train_mod

    console.print(f"run folder [bold]{run_dir}[/]  config {cfg.config_hash()}  epochs {cfg.epochs}")
    stopping.stop_on_signals()  # SIGINT/SIGTERM: `stopped` in status.json, exit 130, the same command resumes
    with loggers.opened(names, run_dir) as on_event:
        status = train_mod.train_run(cfg, run_dir, show_progress=not quiet, on_event=on_event)
    if not cfg.eval.enabled:
        console.print(f"done: not evaluated (eval.enabled false); the trained policy is "
                      f"{rundir.export_dir(run_dir)} (omp_bench.load_policy)", highlight=False)
        return
    evals = rundir.evaluations(run_dir)
    _print_curve(evals)
    console.print(f"done: best success {status.get('best_success', 0):.0%} over {len(evals)} evaluations "
                  f"of {cfg.eval.episodes} seeded episodes ({rundir.eval_log(run_dir)})")


def _dataset_run(overrides: dict, task: str | None, dataset: Path | None, no_eval: bool) -> tuple[str, dict]:
    """(the task, the overrides) of `train` and `config` with --dataset and --no-eval: the task is --task, or,
    for a dataset without a simulator, the dataset's label (docs/data.md)."""
    from omp_bench.core import config
    from omp_bench.sweep.sweeper import dataset_label

    if no_eval:
        overrides = config.deep_update(overrides, {"eval": {"enabled": False}})
    if dataset is not None:
        overrides = config.deep_update(overrides, {"data": {"dataset": str(dataset)}})
    if task is None:
        if dataset is None or not no_eval:
            raise UserError("give --task (omp-bench list tasks), or --dataset PATH --no-eval to train on a dataset "
                            "without a simulator")
        task = dataset_label(dataset)
    return task, overrides


def _print_curve(evals: list[dict]) -> None:
    table = Table(title="evaluations (EMA model)")
    for col in ("epoch", "step", "success", "episodes", "seconds"):
        table.add_column(col, justify="right")
    for r in evals:
        table.add_row(str(r["epoch"]), str(r["step"]), f"{r['success_rate']:.0%}", str(r["episodes"]),
                      f"{r.get('eval_seconds', 0):.0f}")
    console.print(table)


@app.command("config")
def show_config(method: str = typer.Option(..., help="Method name (omp-bench list methods), or module:Class of "
                                            "an Objective subclass."),
                task: Optional[str] = typer.Option(None, help="Task name, e.g. adroit-pen (omp-bench list tasks); "
                                                   "with --dataset and --no-eval, as for train."),
                profile: str = typer.Option("paper", help="Protocol profile (suites/profiles/): paper, clean, "
                                            "mp1-code, quick, smoke."),
                seed: int = typer.Option(0, help="Run seed."),
                set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a setting: section.key=value."),
                dataset: Optional[Path] = typer.Option(None, help="A reference-layout zarr dataset, as for train."),
                no_eval: bool = typer.Option(False, "--no-eval", help="Never evaluate (eval.enabled=false).")):
    """The fully resolved settings of a run as YAML on stdout (its config hash on stderr); nothing runs."""
    import yaml

    from omp_bench.core import config

    task, overrides = _dataset_run(config.parse_set(set_), task, dataset, no_eval)
    cfg = config.resolve(method, task, seed, profile, overrides)
    sys.stdout.write(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    sys.stderr.write(f"config hash {cfg.config_hash()}\n")


@data_app.command("from-numpy")
def data_from_numpy(npz: Path = typer.Argument(..., help="A .npz (np.savez) holding point_cloud, state, action and "
                                               "episode_ends (optional: img, depth)."),
                    out: Path = typer.Option(..., help="The zarr dataset to write (a new path).")):
    """Convert plain numpy arrays into a dataset that `train --dataset` reads (docs/data.md)."""
    from omp_bench.data import convert

    sizes = convert.from_npz(npz, out)
    console.print(f"wrote {out}: {convert.describe(sizes)}", highlight=False)


@data_app.command("check")
def data_check(dataset: Path = typer.Argument(..., help="A zarr dataset in the reference layout.")):
    """Read a dataset as training does and print its sizes (the action and state sizes a run takes from it)."""
    from omp_bench.data import convert
    from omp_bench.data.zarr_io import read_dataset, sizes

    read_dataset(dataset)  # every check training makes (zarr_io.check_layout); one line on what is wrong
    console.print(f"{dataset}: {convert.describe(sizes(dataset))}", highlight=False)


@app.command()
def demos(task: Optional[str] = typer.Option(None, help="One task, e.g. metaworld-reach."),
          suite: Optional[str] = typer.Option(None, help="Every task of a suite, e.g. paper."),
          profile: str = typer.Option("paper", help="Profile whose demo settings are used (as `train` would)."),
          episodes: Optional[int] = typer.Option(None, help="Accepted episodes per task (default: the profile's)."),
          workers: Optional[int] = typer.Option(None, min=1, help="Parallel processes rolling out episodes (of one "
                                                "task or several); default: this machine's cores."),
          set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a setting: section.key=value."),
          out: Optional[Path] = typer.Option(None, help="With --task: write here (a new path) instead of the cache.")):
    """Generate (or find cached) expert demonstrations in the reference zarr layout."""
    import time

    from omp_bench.core import config, cores
    from omp_bench.sweep import suites
    from omp_bench.data import demos as demos_mod

    if (task is None) == (suite is None):
        raise UserError("give exactly one of --task (e.g. metaworld-reach) or --suite (e.g. paper)")
    if out is not None:
        if suite:
            raise UserError("--out goes with --task only")
        preflight.new_folder_path(out, "--out")
    names = [task] if task else suites.load_suite(suite).tasks
    overrides = config.parse_set(set_)
    if episodes is not None:
        overrides = config.deep_update(overrides, {"data": {"demos": episodes}})
    settings = [demos_mod.DemoSettings.from_run(config.resolve("omp-dde", t, 0, profile, overrides)) for t in names]
    t0 = time.time()
    if out is not None:
        info = demos_mod.generate(settings[0], out, workers=workers or cores.given())
        console.print(f"dataset: [bold]{out}[/] (seeds {info['episode_seeds']})")
        return
    paths = demos_mod.ensure_many(settings, workers=workers)
    table = Table(title=f"expert demonstrations ({time.time() - t0:.0f} s, {workers or cores.given()} workers)")
    table.add_column("task")
    table.add_column("dataset")
    for s_, p in zip(settings, paths):
        table.add_row(s_.task, str(p))
    console.print(table)


@list_app.command("methods")
def list_methods():
    """The methods with their NFE and where each comes from: built in, or the entry point of an installed
    distribution (group omp_bench.methods; a broken one is listed with why it is refused). Any Objective subclass
    can also be named as module:Class (docs/methods.md)."""
    from rich.markup import escape

    from omp_bench.methods import registry as methods

    table = Table(title="methods", caption="also: --methods module:Class, any Objective subclass (docs/methods.md)")
    for col in ("method", "NFE", "from", "description"):
        table.add_column(col)
    for name, spec, origin in methods.listing():
        table.add_row(escape(name), str(spec.nfe) if spec else "-", escape(origin),
                      escape(spec.description) if spec else "")
    _wide().print(table)


@list_app.command("tasks")
def list_tasks():
    """Every task with its family and difficulty group; then the plugin tasks of the omp_bench.tasks entry points
    (any gymnasium env of the contract is a task too, as gym:<module>:<env id>: docs/tasks.md)."""
    from omp_bench.envs import gym_tasks, tasks

    table = Table(title="tasks")
    for col in ("task", "family", "group", "in paper"):
        table.add_column(col)
    for spec in tasks.registry().values():
        table.add_row(spec.name, spec.family, spec.group, "yes" if spec.in_paper else "")
    for name, entry_point in gym_tasks.entry_point_tasks().items():
        table.add_row(name, gym_tasks.FAMILY, f"entry point {entry_point}", "")
    console.print(table)


def _methods_arg(value: str) -> list[str]:
    from omp_bench.methods import registry as methods

    names = methods.names() if value == "all" else [m.strip() for m in value.split(",") if m.strip()]
    for name in names:
        methods.get(name)
    return names


def _ints(value: str) -> list[int]:
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"expected a comma-separated list of integers, got {value!r}") from None


@bench_app.command("memory")
def profile_memory(methods_: str = typer.Option("omp-jvp,omp-dde,mp1", "--methods", help="Methods, or 'all'."),
                   task: str = typer.Option("adroit-hammer", help="Task whose action/state sizes are used."),
                   horizons: str = typer.Option("4,16", help="Prediction horizons."),
                   points: str = typer.Option("512,1024", help="Points per cloud."),
                   batch: int = typer.Option(128, min=1, help="Batch size."),
                   profile: str = typer.Option("paper", help="Profile whose network is measured."),
                   jvp_modes: str = typer.Option("forward,forward-nograd,mp1",
                                                 help="JVP forms for JVP methods: forward, forward-nograd, mp1."),
                   device: str = typer.Option("auto", help="cuda, cpu, ..."),
                   amp: bool = typer.Option(False, "--amp", help="The step under bf16 autocast (train.amp; a "
                                            "profile's train.amp is honoured too)."),
                   out: Path = typer.Option(Path("results/bench/memory.json"), help="JSON for `table --memory`.")):
    """Training memory of one step per configuration, each in a fresh subprocess."""
    from omp_bench.core import stack as envinfo
    from omp_bench.methods import registry as methods
    from omp_bench.envs import tasks

    tasks.get(task)
    preflight.file_path(out, "--out")
    from omp_bench.methods.meanflow import JVP_MODES

    modes = [m.strip() for m in jvp_modes.split(",") if m.strip()]
    for m in modes:
        if m not in JVP_MODES:
            raise UserError(f"unknown jvp mode {m!r}; allowed: {', '.join(JVP_MODES)}")
    chosen, sizes = _methods_arg(methods_), (_ints(horizons), _ints(points))
    dev = envinfo.resolve_device(device)
    from omp_bench.bench import profiling

    rows = []
    for method in chosen:
        is_jvp = methods.get(method).objective_settings({}).get("derivative") == "jvp"
        for mode in (modes if is_jvp else [None]):
            over = {**({"objective": {"jvp_mode": mode}} if mode else {}), **({"train": {"amp": True}} if amp else {})}
            for h in sizes[0]:
                for p in sizes[1]:
                    with console.status(f"{method} {mode or ''} horizon {h} points {p} ..."):
                        r = profiling.memory_in_subprocess(method, task, h, p, batch, profile, dev, over)
                    if mode:
                        r.method = f"{method} ({mode} JVP)"
                    rows.append(r)
    head = profiling.header(dev, batch=batch)
    head.update(profile=profile, task=task, autocast="bf16" if any(r.amp for r in rows) else "none")
    profiling.save_json(out, head, rows)
    cols = [("method", "method"), ("horizon", "horizon"), ("points", "points"), ("params_m", "params (M)"),
            ("saved_for_backward_mb", "saved for backward (MB)"), ("held_mb", "held between steps (MB)"),
            ("peak_allocated_mb" if dev.startswith("cuda") else "peak_rss_above_baseline_mb",
             "peak allocated (MB)" if dev.startswith("cuda") else "peak RSS above baseline (MB)"),
            ("step_seconds", "step (s)")]
    from dataclasses import asdict

    md = profiling.markdown(head, [asdict(r) for r in rows], cols)
    from omp_bench.core.store import atomic_write_text

    atomic_write_text(out.with_suffix(".md"), md)
    print(md)
    console.print(f"wrote {out} and {out.with_suffix('.md')}")


@bench_app.command("latency")
def profile_latency(methods_: str = typer.Option("all", "--methods", help="Methods, or 'all'."),
                    task: str = typer.Option("metaworld-reach", help="Task whose sizes are used."),
                    profile: str = typer.Option("paper", help="Profile whose network is measured."),
                    calls: int = typer.Option(50, min=1, help="Interleaved rounds: timed calls per method and part."),
                    warmup: int = typer.Option(10, min=0, help="Warm-up rounds."),
                    compile_: bool = typer.Option(False, "--compile", help="torch.compile the UNet."),
                    onnx: bool = typer.Option(False, "--onnx", help="Also time each sampler's ONNX graph on "
                                              "onnxruntime (CPU), in the same rounds."),
                    device: str = typer.Option("auto", help="cuda, cpu, ..."),
                    out: Path = typer.Option(Path("results/bench/latency.json"), help="JSON output.")):
    """Time to produce one action chunk at batch 1 against its floor (encoder + NFE UNet forwards): every
    method's call, encoder and bare forward in the same interleaved rounds; medians with 95% intervals. --onnx adds
    onnxruntime rows beside torch's."""
    from dataclasses import asdict

    from omp_bench.core import stack as envinfo
    from omp_bench.core.store import atomic_write_text
    from omp_bench.envs import tasks

    tasks.get(task)
    preflight.file_path(out, "--out")
    chosen = _methods_arg(methods_)
    dev = envinfo.resolve_device(device)
    if onnx:
        if dev != "cpu":
            raise UserError(f"--onnx times onnxruntime's CPU provider beside torch on the same CPU; use --device cpu, "
                            f"not {dev}")
        from omp_bench.model.onnx_export import require_onnx

        require_onnx()
    from omp_bench.bench import interleaved, latency, profiling  # torch: after the checks

    load = interleaved.LoadSpan()
    with console.status(f"{calls} interleaved rounds ({profile} network) ..."):
        rows = latency.measure_floor_latency(chosen, task, profile, dev, calls, warmup, compile_=compile_, onnx=onnx)
    head = profiling.header(dev, batch=1, compiled=compile_)
    if onnx:
        import onnxruntime

        head["onnxruntime"] = onnxruntime.__version__
    head.update(profile=profile, rounds=calls, warmup=warmup, clock=latency.reported_clock(dev),
                load=load.text())
    # the JSON keeps the reported clock's rows (what `plot speed-success` reads); the Markdown shows every clock
    profiling.save_json(out, head, [r for r in rows if r.clock == head["clock"]])
    md = profiling.markdown(head, [asdict(r) for r in rows], latency.COLUMNS)
    atomic_write_text(out.with_suffix(".md"), md)
    print(md)


@bench_app.command("train-step")
def profile_train_step(method: str = typer.Option("omp-dde", help="Method."),
                       profiles: str = typer.Option("paper,quick", help="Profiles whose networks are timed."),
                       batch: int = typer.Option(128, min=1, help="Batch size."),
                       points: int = typer.Option(512, min=1, help="Points per cloud."),
                       steps: int = typer.Option(3, min=1, help="Timed steps per configuration."),
                       out: Path = typer.Option(Path("results/bench/train_step.md"), help="Markdown output.")):
    """Training-step time with nn.Conv1d against the unfold form, side by side in one process."""
    from dataclasses import asdict

    from omp_bench.core.config import load_profile
    from omp_bench.core.store import atomic_write_text
    from omp_bench.methods import registry as methods_registry

    methods_registry.get(method)
    preflight.file_path(out, "--out")
    chosen = [p.strip() for p in profiles.split(",") if p.strip()]
    for prof in chosen:
        load_profile(prof)
    from omp_bench.bench import profiling, step_rate  # torch: after the checks

    import torch

    torch.set_num_threads(profiling.header("cpu")["threads"])  # the steps' thread count (OMP_BENCH_THREADS)
    with console.status(f"{step_rate.MATMUL_SIZE} x {step_rate.MATMUL_SIZE} matmul ..."):
        peak = step_rate.matmul_gflops()
    rows = []
    for prof in chosen:
        for impl in ("torch", "unfold"):
            with console.status(f"{prof} {impl} ..."):
                rows.append(asdict(profiling.measure_train_step(method, "metaworld-reach", prof, impl, batch,
                                                                points, steps, peak_gflops=peak)))
    for row in rows:
        row["of_peak"] = row["gflops_per_s"] / peak
    head = profiling.header("cpu", batch=batch)
    head.update(method=method, points=points, matmul=f"{peak:.1f} GFLOP/s ({step_rate.MATMUL_SIZE}^2 fp32, "
                                                     f"{torch.get_num_threads()} thread(s))",
                rates="GFLOP per second of CPU time")
    md = profiling.markdown(head, rows, [("network", "network"), ("conv_impl", "conv"), ("params_m", "params (M)"),
                                         ("step_seconds", "step (s)"), ("encoder_share", "encoder share"),
                                         ("gflop", "GFLOP / step"), ("gflops_per_s", "GFLOP/s"),
                                         ("of_peak", "of matmul rate")])
    for row in rows:
        if row["top_ops"]:
            md += (f"\nWhere the time of a {row['network']} {row['conv_impl']} step goes ({row['of_peak']:.0%} of the "
                   f"matmul rate; torch.profiler, self CPU time of one step):\n\n")
            md += profiling.markdown({"step (s)": f"{row['step_seconds']:.3f}"}, row["top_ops"],
                                     [("op", "op"), ("calls", "calls"), ("self_ms", "self ms"), ("share", "share"),
                                      ("gflops_per_s", "op GFLOP/s")])
    atomic_write_text(out, md)
    print(md)


@bench_app.command("syncs")
def profile_syncs(methods_: str = typer.Option("all", "--methods", help="Methods, or 'all'."),
                  profile: str = typer.Option("smoke", help="Profile whose network and settings are stepped."),
                  device: str = typer.Option("meta", help="meta (a stand-in for CUDA: nothing is computed) or cuda."),
                  out: Path = typer.Option(Path("results/bench/syncs.md"), help="Markdown output.")):
    """Host waits for the device in one steady-state training step per method (the goal: at most one)."""
    from dataclasses import asdict

    from omp_bench.core.config import load_profile
    from omp_bench.core.store import atomic_write_text

    chosen = _methods_arg(methods_)
    load_profile(profile)
    preflight.file_path(out, "--out")
    if device != "meta":
        if not device.startswith("cuda"):
            raise UserError(f"--device {device!r}: allowed: meta (a stand-in for CUDA), cuda, cuda:N (nothing waits "
                            f"for a CPU)")
        import torch

        if not torch.cuda.is_available():
            raise UserError(f"--device {device!r}: CUDA is not available here (torch {torch.__version__}); "
                            f"use --device meta, the stand-in for CUDA")
        device = preflight.device(device, "--device")
    from omp_bench.bench import host_syncs, profiling  # torch: after the checks

    rows = []
    for method in chosen:
        with console.status(f"{method} ..."):
            row = asdict(host_syncs.step_syncs(method, device, profile))
        rows.append({**row, "met": "met" if row["per_step"] <= 1 else "not met"})
    head = profiling.header(device)
    if device == "meta":
        head["device"] = "meta (a stand-in for CUDA: each read of the device counted and answered, nothing computed)"
    head.update(profile=profile)
    md = profiling.markdown(head, rows, [("method", "method"), ("per_step", "host waits per step"),
                                         ("events", "what waited"), ("met", "at most one")])
    atomic_write_text(out, md)
    print(md)


@bench_app.command("derivatives")
def profile_derivatives(task: str = typer.Option("adroit-hammer", help="Task whose action/state sizes are used."),
                        profile: str = typer.Option("paper", help="Profile whose network is timed."),
                        batch: int = typer.Option(16, help="Batch size."),
                        points: int = typer.Option(512, help="Points per cloud."),
                        rounds: int = typer.Option(4, help="Interleaved rounds (one step of each form per round)."),
                        device: str = typer.Option("auto", help="cuda, cpu, ..."),
                        out: Path = typer.Option(Path("results/bench/derivatives.md"), help="Markdown output.")):
    """What du/dt costs: OMP-JVP (one forward-mode pass; and no-grad JVP + forward), OMP-DDE and MP1
    (double-backward JVP) training steps on one network, interleaved, with medians, intervals, each one's paired
    ratio to OMP-DDE and the OMP-JVP goals (<= 1.15x OMP-DDE, <= 0.9x MP1)."""
    from omp_bench.core import stack as envinfo
    from omp_bench.core.store import atomic_write_text
    from omp_bench.envs import tasks

    tasks.get(task)
    if rounds < 1:
        raise UserError(f"--rounds must be >= 1, got {rounds}")
    preflight.file_path(out, "--out")
    dev = envinfo.resolve_device(device)
    from omp_bench.bench import derivatives, interleaved, profiling  # torch: after the checks
    load = interleaved.LoadSpan()
    steps = len(derivatives.CONFIGURATIONS)
    with console.status(f"{rounds} interleaved rounds of {steps} training steps ({profile} network) ..."):
        rows, goals = derivatives.compare_derivative_steps(task, profile, batch, points, rounds, dev)
    head = profiling.header(dev, batch=batch)
    head.update(profile=profile, task=task, points=points, rounds=rounds,
                load=load.text())
    md = derivatives.markdown(head, rows, goals)
    atomic_write_text(out, md)
    print(md)


@bench_app.command("dde-precision")
def bench_dde_precision(down_dims: str = typer.Option("512,1024,2048", help="UNet widths (the paper's: 512,1024,2048)."),
                        batch: int = typer.Option(8, min=1, help="Samples, all moving (r < t)."),
                        epsilons: str = typer.Option("0.005,0.001,0.0001", help="DDE steps, comma-separated."),
                        seed: int = typer.Option(0, min=0, help="Seed of the random weights and the batch."),
                        device: str = typer.Option("cpu", help="cpu (TF32 emulated) or cuda (its own TF32)."),
                        out: Path = typer.Option(Path("results/bench/dde_precision.md"), help="Markdown output.")):
    """How much of OMP-DDE's du/dt is rounding: its relative error (and the target's) against a float64
    forward-mode reference, by the step's precision (float32, TF32 convolutions, bf16 autocast) and
    objective.dde_precision (fp32, inherit), on the paper's UNet with random weights."""
    from omp_bench.core import stack as envinfo
    from omp_bench.core.config import parse_set
    from omp_bench.core.store import atomic_write_text

    parsed = parse_set([f"d=[{down_dims}]", f"e=[{epsilons}]"])
    dims, eps = parsed["d"], parsed["e"]
    if not all(isinstance(d, int) and d > 0 and d % 8 == 0 for d in dims):
        raise UserError(f"--down-dims {down_dims!r}: positive multiples of 8 (the UNet's 8 groups), comma-separated")
    if not all(isinstance(e, (int, float)) and 0 < e <= 0.05 for e in eps):
        raise UserError(f"--epsilons {epsilons!r}: numbers in (0, 0.05], comma-separated")
    preflight.file_path(out, "--out")
    dev = envinfo.resolve_device(device)
    import torch

    from omp_bench.bench import dde_precision, interleaved, profiling  # torch: after the checks

    torch.set_num_threads(int(os.environ.get("OMP_BENCH_THREADS", "1")))  # what the header says
    load = interleaved.LoadSpan()
    with console.status(f"du/dt errors on a UNet of widths {dims} ..."):
        c = dde_precision.case(dims, batch, dev, seed)
        rows = dde_precision.table(c, eps)
    head = profiling.header(dev, batch=batch)
    head.update(down_dims=dims, params_m=round(sum(p.numel() for p in c.net.parameters()) / 1e6, 1), seed=seed,
                tf32="emulated (operands rounded to 10 mantissa bits)" if dev == "cpu" else "the device's",
                load=load.text())
    md = "_" + ", ".join(f"{k}: {v}" for k, v in head.items()) + "_\n\n" + dde_precision.markdown(rows, eps)
    atomic_write_text(out, md)
    print(md)


def _check_rollout_bench(method: str, task: str, profile: str, out: Path) -> None:
    """The arguments of a benchmark that rolls out a policy, checked before torch and the simulators load."""
    from omp_bench.core.config import load_profile
    from omp_bench.envs import tasks
    from omp_bench.methods import registry as methods_registry

    methods_registry.get(method)
    tasks.get(task)
    load_profile(profile)
    preflight.file_path(out, "--out")


@bench_app.command("eval-workers")
def bench_eval_workers(method: str = typer.Option("omp-dde", help="Method whose (untrained) policy acts."),
                       task: str = typer.Option("metaworld-reach", help="Task whose episodes are rolled out."),
                       profile: str = typer.Option("quick", help="Profile whose network and env settings are used."),
                       workers: int = typer.Option(2, min=2, help="Parallel environments to compare with one."),
                       episodes: int = typer.Option(4, min=1, help="Seeded episodes per evaluation."),
                       length: int = typer.Option(200, min=1, help="Steps per episode."),
                       rounds: int = typer.Option(3, min=1, help="Interleaved rounds (one evaluation of each)."),
                       out: Path = typer.Option(Path("results/bench/eval_workers.md"), help="Markdown output.")):
    """One evaluation as before (one environment observing every step) against one observing only what the policy
    reads and N parallel environments (gymnasium AsyncVectorEnv), interleaved, with the paired wall-time ratios and
    whether the per-episode results agree."""
    from omp_bench.core.store import atomic_write_text

    _check_rollout_bench(method, task, profile, out)
    from dataclasses import asdict

    from omp_bench.bench import eval_workers, interleaved, profiling  # torch and the simulators: after the checks

    load = interleaved.LoadSpan()
    with console.status(f"{rounds} interleaved rounds of {episodes} episodes, 3 configurations ..."):
        rows, same = eval_workers.compare_eval_workers(method, task, profile, workers, episodes, length, rounds)
    head = profiling.header("cpu", batch=1)
    head.update(method=method, task=task, profile=profile, episodes=episodes, episode_length=length, rounds=rounds,
                load=load.text(),
                same_per_episode_results="yes" if same else "NO")
    md = profiling.markdown(head, [asdict(r) for r in rows], interleaved.COLUMNS)
    atomic_write_text(out, md)
    print(md)


@bench_app.command("eval-step")
def bench_eval_step(method: str = typer.Option("omp-dde", help="Method whose (untrained) policy acts."),
                    task: str = typer.Option("metaworld-reach", help="Task whose episodes are rolled out."),
                    profile: str = typer.Option("quick", help="Profile whose network and env settings are used."),
                    episodes: int = typer.Option(2, min=1, help="Seeded episodes timed (after one untimed)."),
                    length: Optional[int] = typer.Option(None, min=1, help="Steps per episode (default: the "
                                                                           "profile's)."),
                    fps_rounds: int = typer.Option(5, min=1, help="Interleaved rounds of the FPS comparison."),
                    out: Path = typer.Option(Path("results/bench/eval_step.md"), help="Markdown output.")):
    """Where an evaluation decision's time goes (physics, render, read-back, crop, FPS, policy), beside the bare
    physics step, and today's exact FPS and fpsample's variants against fpsample.fps_sampling on the clouds the
    rollout sampled."""
    from omp_bench.core.store import atomic_write_text

    _check_rollout_bench(method, task, profile, out)
    from omp_bench.bench import eval_step, interleaved, profiling  # torch and the simulators: after the checks

    load = interleaved.LoadSpan()
    with console.status(f"{episodes} episodes of {task} ..."):
        stages, totals, clouds = eval_step.measure_eval_step(method, task, profile, episodes, length)
    with console.status(f"{fps_rounds} rounds of FPS variants ..."):
        fps_rows, same, compared = eval_step.compare_fps(clouds, fps_rounds)
    md = eval_step.markdown(stages, totals, fps_rows, same, compared, {
        **profiling.header("cpu", batch=1), "method": method, "task": task, "profile": profile,
        "episodes": episodes, "load": load.text()})
    atomic_write_text(out, md)
    print(md)


@bench_app.command("demos")
def bench_demos(task: str = typer.Option("metaworld-drawer-close", help="Task whose dataset is built."),
                profile: str = typer.Option("quick", help="Profile whose demo settings are used."),
                episodes: Optional[int] = typer.Option(None, min=1, help="Accepted episodes (default: the "
                                                                         "profile's)."),
                workers: int = typer.Option(2, min=2, help="Processes to compare with the serial build."),
                rounds: int = typer.Option(3, min=1, help="Interleaved rounds (one build of each)."),
                out: Path = typer.Option(Path("results/bench/demos.md"), help="Markdown output.")):
    """One task's expert dataset built on N processes against serially, interleaved, with the paired ratios
    (wall, and CPU time including the workers') and whether every build has the same content hash."""
    from dataclasses import asdict

    from omp_bench.core import config
    from omp_bench.core.store import atomic_write_text
    from omp_bench.data import demos as demos_mod

    overrides = {"data": {"demos": episodes}} if episodes else {}
    settings = demos_mod.DemoSettings.from_run(config.resolve("omp-dde", task, 0, profile, overrides))
    preflight.file_path(out, "--out")
    from omp_bench.bench import demo_build, interleaved, profiling

    load = interleaved.LoadSpan()
    with console.status(f"{rounds} interleaved rounds of {settings.episodes} episodes, serial and {workers} "
                        f"processes ..."):
        rows, hashes = demo_build.compare_demo_build(settings, workers, rounds)
    head = profiling.header("cpu")
    head.update(task=task, profile=profile, episodes=settings.episodes, points=settings.points, rounds=rounds,
                load=load.text(),
                same_dataset_hash="yes" if len(hashes) == 1 else f"NO ({len(hashes)} different)",
                content_hash=sorted(hashes)[0][:16])
    md = profiling.markdown(head, [asdict(r) for r in rows], interleaved.COLUMNS)
    atomic_write_text(out, md)
    print(md)


@bench_app.command("startup")
def bench_startup(task: str = typer.Option("metaworld-reach", help="Task whose environment a worker builds."),
                  profile: str = typer.Option("quick", help="Profile whose env settings are used."),
                  rounds: int = typer.Option(5, min=1, help="Interleaved rounds (one fresh process of each)."),
                  out: Path = typer.Option(Path("results/bench/startup.md"), help="Markdown output.")):
    """An evaluation worker's start-up to its first step, and the vector env's spaces in its parent, before and
    after run/env_worker.py, each a fresh interpreter, interleaved: wall and the child's CPU, paired ratios."""
    from omp_bench.core.config import load_profile
    from omp_bench.core.store import atomic_write_text
    from omp_bench.envs import tasks

    tasks.get(task)
    load_profile(profile)
    preflight.file_path(out, "--out")
    from omp_bench.bench import interleaved, profiling, startup

    load = interleaved.LoadSpan()
    with console.status(f"{rounds} interleaved rounds of 4 fresh processes ..."):
        rows = startup.compare_startup(task, profile, rounds)
    head = profiling.header("cpu", batch=1)
    head.update(task=task, profile=profile, rounds=rounds, load=load.text(),
                cpu="the child process's own (kernel accounting)")
    md = profiling.markdown(head, rows, startup.COLUMNS)
    atomic_write_text(out, md)
    print(md)


@bench_app.command("reeval-workers")
def bench_reeval_workers(run: Optional[Path] = typer.Option(None, "--run", help="Run folder to re-evaluate (a "
                                                            "copy of it; default: a smoke run trained first)."),
                         episodes: int = typer.Option(40, min=1, help="Episodes of each reeval command."),
                         workers: int = typer.Option(2, min=2, help="Workers to compare with one."),
                         rounds: int = typer.Option(3, min=1, help="Interleaved rounds (one command of each)."),
                         out: Path = typer.Option(Path("results/bench/reeval_workers.md"), help="Markdown output.")):
    """The whole `omp-bench reeval --episodes E --workers N` command against `--workers 1`, each a fresh process,
    interleaved: wall and CPU (with the workers'), the paired ratio, and whether the per-episode results agree."""
    from omp_bench.core.store import atomic_write_text

    if run is not None:
        rundir.read_config(run)  # refuses a folder without config.yaml
    preflight.file_path(out, "--out")
    from dataclasses import asdict

    from omp_bench.bench import interleaved, profiling, reeval_workers

    load = interleaved.LoadSpan()
    with console.status(f"{rounds} interleaved rounds of reeval --episodes {episodes} on 1 and {workers} workers"):
        rows, same, facts = reeval_workers.compare_reeval_workers(run, episodes, workers, rounds)
    head = profiling.header("cpu", batch=1)
    head.update(**facts, episodes=episodes, rounds=rounds, load=load.text(),
                same_per_episode_results="yes" if same else "NO")
    md = profiling.markdown(head, [asdict(r) for r in rows], interleaved.COLUMNS)
    atomic_write_text(out, md)
    print(md)


@bench_app.command("demo-job")
def bench_demo_job(baseline: Path = typer.Option(..., "--baseline", help="Another checkout to compare with, set "
                                                 "up with `make install` (git worktree add DIR COMMIT)."),
                   rounds: int = typer.Option(2, min=1, help="Interleaved rounds (one job of each)."),
                   out: Path = typer.Option(Path("results/bench/demo_job.md"), help="Markdown output.")):
    """`make demo`'s job (after install) here against the same job in --baseline, interleaved: wall and CPU (with
    the run's workers), the paired ratio, and each round's final success beside the baseline's Wilson interval."""
    import subprocess
    from dataclasses import asdict

    from omp_bench.bench import demo_job, interleaved, profiling
    from omp_bench.core.store import atomic_write_text

    demo_job.baseline_command(baseline)  # refused before any job runs
    preflight.file_path(out, "--out")
    commit = subprocess.run(["git", "-C", str(baseline), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "?"
    label = f"baseline {commit}"
    load = interleaved.LoadSpan()
    with console.status(f"{rounds} interleaved rounds of make demo's job, here and in {baseline}"):
        rows, per_round = demo_job.compare_demo_job(baseline, rounds, label)
    head = profiling.header("cpu")
    head.update(threads="each job's own (its environment.json)", job="omp-bench " + " ".join(demo_job.DEMO_JOB),
                baseline=f"{baseline} ({commit})",
                rounds=rounds, load=load.text())
    md = (profiling.markdown(head, [asdict(r) for r in rows], interleaved.COLUMNS) + "\n"
          + profiling.markdown({"per round": "final success is the run's last evaluation"},
                               demo_job.round_rows(per_round), demo_job.ROUND_COLUMNS))
    atomic_write_text(out, md)
    print(md)


@bench_app.command("dry-run")
def bench_dry_run(suite: str = typer.Option("paper", help="Suite whose sweep is planned."),
                  methods: str = typer.Option("all", help="Methods, as `run --methods` takes them."),
                  seeds: str = typer.Option("0,10,20", help="Seeds, as `run --seeds` takes them."),
                  rounds: int = typer.Option(5, min=1, help="Timed dry runs (after one untimed)."),
                  out: Path = typer.Option(Path("results/bench/dry_run.md"), help="Markdown output.")):
    """What planning a sweep costs: `omp-bench run --suite S --methods M --seeds K --dry-run` in a fresh interpreter,
    wall and CPU time over rounds, against the goal of under 2 s of CPU for the paper's 666 runs."""
    from omp_bench.core.store import atomic_write_text
    from omp_bench.sweep.suites import load_suite

    load_suite(suite)
    preflight.file_path(out, "--out")
    from omp_bench.bench import dry_run, interleaved, profiling

    args = ["--suite", suite, "--methods", methods, "--seeds", seeds]
    load = interleaved.LoadSpan()
    with console.status(f"{rounds + 1} dry runs of the {suite} sweep ..."):
        rows, said = dry_run.time_dry_run(args, rounds)
    head = profiling.header("cpu")
    head.update(command=f"omp-bench run {' '.join(args)} --dry-run",
                planned=dry_run.planned(said),
                load=load.text())
    md = profiling.markdown(head, rows, dry_run.COLUMNS)
    atomic_write_text(out, md)
    print(md)


@bench_app.command("report")
def bench_report(runs: int = typer.Option(100, help="Run folders in the synthetic experiment."),
                 rounds: int = typer.Option(3, min=1, help="Timed rounds of each case."),
                 reps: int = typer.Option(2000, help="Bootstrap resamples of the site's statistics."),
                 out: Path = typer.Option(Path("results/bench/report_site.md"), help="Markdown output.")):
    """What `omp-bench report` costs on a synthetic experiment of N finished runs, in a fresh interpreter: cold
    (an empty site folder), warm (nothing changed) and after one new evaluation (the statistics recomputed)."""
    from omp_bench.bench import interleaved, profiling, report_site
    from omp_bench.core.store import atomic_write_text

    preflight.file_path(out, "--out")
    if reps < 100:
        raise UserError(f"--reps must be at least 100 for a 95% interval, got {reps}")
    load = interleaved.LoadSpan()
    with console.status(f"{runs} synthetic runs, {3 * rounds} reports ..."):
        rows, made = report_site.time_report(runs, rounds, reps)
    head = profiling.header("cpu")
    head.update(command=f"omp-bench report --experiment bench --reps {reps}", runs=made,
                load=load.text())
    md = profiling.markdown(head, rows, report_site.COLUMNS)
    atomic_write_text(out, md)
    print(md)


# the names before `bench` (the word "profile" now means the protocol profile only); hidden, still working
for _old, _command in {"profile-memory": profile_memory, "profile-latency": profile_latency,
                       "profile-train-step": profile_train_step, "profile-derivatives": profile_derivatives}.items():
    app.command(_old, hidden=True)(_command)


@app.command()
def table(results: Path = typer.Option(Path("results/runs"), help="Results folder."),
          experiment: Optional[str] = typer.Option(None, help="One experiment folder (default: all)."),
          ablation: bool = typer.Option(False, "--ablation", help="The loss-ablation block."),
          epsilon: bool = typer.Option(False, "--epsilon", help="The OMP-DDE epsilon table."),
          horizon: bool = typer.Option(False, "--horizon", help="The action-chunk horizon table."),
          memory: bool = typer.Option(False, "--memory", help="The training-memory table (profiler output)."),
          per_task: bool = typer.Option(False, "--per-task", help="Every task's own row."),
          grid: Optional[str] = typer.Option(None, "--grid", help="An ablation grid's table (suites/ablations/), "
                                             "e.g. lambda-da, dde-tangent: a row per method and variant."),
          paper: bool = typer.Option(False, "--paper", help="The published numbers beside each cell."),
          stats: bool = typer.Option(False, "--stats", help="Add IQM, mean, median, optimality gap with 95% "
                                     "bootstrap intervals and P(X > Y) (rliable); CSV: the statistics only."),
          reps: int = typer.Option(2000, help="With --stats: bootstrap resamples."),
          stats_seed: int = typer.Option(0, "--stats-seed", help="With --stats: seed of the bootstrap."),
          score: str = typer.Option("top5", help="Per-run score: top5, max, last, last-K, top5-reeval."),
          fmt: str = typer.Option("markdown", "--format", help="markdown, latex or csv."),
          memory_json: Path = typer.Option(Path("results/bench/memory.json"), help="For --memory."),
          out: Optional[Path] = typer.Option(None, help="Write the table here as well.")):
    """The paper's tables from the results folder's evaluation logs."""
    from omp_bench.report import tables
    from omp_bench.core.store import atomic_write_text

    chosen = [k for k, on in (("ablation", ablation), ("epsilon", epsilon), ("horizon", horizon)) if on]
    if len(chosen) + memory + per_task + (grid is not None) > 1:
        raise UserError("choose at most one of --ablation, --epsilon, --horizon, --memory, --per-task, --grid")
    if fmt not in ("markdown", "latex", "csv"):
        raise UserError(f"unknown format {fmt!r}; allowed: markdown, latex, csv")
    from omp_bench.report.scoring import scorer

    scorer(score)  # an unknown score is refused before any log is read
    if out is not None:
        preflight.file_path(out, "--out")
    if stats and (memory or per_task):
        raise UserError("--stats goes with the method tables, not with --memory or --per-task")
    if reps < 100:
        raise UserError(f"--reps must be at least 100 for a 95% interval, got {reps}")
    if stats:
        from omp_bench.report import stats as stats_mod

        runs = tables.collect(results, experiment, score)
        with console.status(f"bootstrapping ({reps} resamples) ..."):
            section = stats_mod.report(runs, fmt, score, reps, stats_seed)
        text = section if fmt == "csv" else (
            tables.make_table(results, chosen[0] if chosen else "main", fmt, paper, score, experiment)
            + "\n" + section)
    elif memory:
        text = tables.memory_table(memory_json, fmt)
    elif per_task:
        text = tables.per_task_table(results, score, experiment, fmt)
    elif grid is not None:
        text = tables.grid_table(results, grid, fmt, score, experiment)
    else:
        text = tables.make_table(results, chosen[0] if chosen else "main", fmt, paper, score, experiment)
        note = tables.no_runs_note(results, paper)  # --paper in a fresh clone: the published numbers alone
        if note and fmt == "csv":  # CSV carries no caption, so the note goes to stderr
            Console(stderr=True).print(note, highlight=False, soft_wrap=True)
    if out:
        atomic_write_text(out, text)
    print(text)


@app.command()
def plot(kind: str = typer.Argument(..., help="curves, speed-success, velocity, intervals, profiles or "
                                    "improvement."),
         results: Path = typer.Option(Path("results/runs"), help="Results folder."),
         experiment: Optional[str] = typer.Option(None, help="One experiment folder."),
         score: str = typer.Option("top5", help="Per-run score (speed-success and the statistics' figures)."),
         reps: int = typer.Option(2000, help="Bootstrap resamples (intervals, profiles, improvement)."),
         stats_seed: int = typer.Option(0, "--stats-seed", help="Seed of the bootstrap."),
         latency_json: Path = typer.Option(Path("results/bench/latency.json"), help="For speed-success."),
         tasks_: str = typer.Option("metaworld-plate-slide,metaworld-reach,metaworld-door-open,adroit-door",
                                    "--tasks", help="For velocity: tasks whose demos are plotted."),
         out: Path = typer.Option(Path("results/figures"), help="Output folder.")):
    """Figures (PNG + PDF): training curves, speed vs success, demonstration velocity magnitudes, and the
    statistics: aggregate intervals, performance profiles, probability of improvement."""
    from omp_bench.report import figures, stats_plots

    plots = ["curves", "speed-success", "velocity", *stats_plots.KINDS]
    if kind not in plots:
        raise UserError(f"unknown plot {kind!r}; allowed: {', '.join(plots)}")
    preflight.folder_path(out, "--out")
    if kind in stats_plots.KINDS:
        if reps < 100:
            raise UserError(f"--reps must be at least 100 for a 95% interval, got {reps}")
        with console.status(f"bootstrapping ({reps} resamples) ..."):
            paths = stats_plots.KINDS[kind](results, out, experiment, score, reps, stats_seed)
    elif kind == "curves":
        paths = figures.training_curves(results, out, experiment)
    elif kind == "speed-success":
        paths = figures.speed_success(results, latency_json, out, experiment, score)
    elif kind == "velocity":
        from omp_bench.core import config
        from omp_bench.data.demos import DemoSettings, ensure

        names = [t.strip() for t in tasks_.split(",") if t.strip()]
        datasets = {}
        for t in names:
            cfg = config.resolve("omp-dde", t, 0, "paper")
            with console.status(f"demos for {t} ..."):
                datasets[t] = ensure(DemoSettings.from_run(cfg))
        paths = figures.velocity_distribution(datasets, out)
    for p in paths:
        console.print(f"wrote {p}")


@app.command()
def report(experiment: str = typer.Option(..., help="The experiment folder under --results."),
           out: Path = typer.Option(Path("site"), help="Folder for the site (open OUT/index.html)."),
           results: Path = typer.Option(RESULTS, "--results", help="Results folder."),
           score: str = typer.Option("top5", help="Per-run score: top5, max, last, last-K, top5-reeval."),
           reps: int = typer.Option(2000, help="Bootstrap resamples of the statistics."),
           stats_seed: int = typer.Option(0, "--stats-seed", help="Seed of the bootstrap."),
           watch: float = typer.Option(0.0, "--watch", help="Rebuild whenever the experiment's files change, "
                                       "checking every this many seconds, until Ctrl-C (0: build once)."),
           stats_every: Optional[float] = typer.Option(None, "--stats-every", help="Recompute the statistics "
                                                       "(minutes of bootstrap for 100 runs) at most every this "
                                                       "many seconds (default: 0, on any score change; with "
                                                       "--watch 600); between, the page says they are older.")):
    """A static results site of one experiment (no server, no network): the paper table, per-task table,
    statistics, learning and loss curves, and a page per run with its config, evaluations and videos."""
    import shlex

    from omp_bench.report import site

    if reps < 100:
        raise UserError(f"--reps must be at least 100 for a 95% interval, got {reps}")
    if watch < 0:
        raise UserError(f"--watch must be 0 (build once) or a positive number of seconds, got {watch:g}")
    if stats_every is not None and stats_every < 0:
        raise UserError(f"--stats-every must be 0 or a positive number of seconds, got {stats_every:g}")
    command = shlex.join(["omp-bench", *sys.argv[1:]])
    every = stats_every if stats_every is not None else (600.0 if watch else 0.0)
    kw = dict(score=score, reps=reps, seed=stats_seed, command=command, stats_every=every)
    if watch:
        site.watch(results, experiment, out, watch, report=lambda m: console.print(m, highlight=False), **kw)
    with console.status(f"writing the site of {experiment} ..."):
        index = site.build(results, experiment, out, **kw)
    console.print(f"wrote {index} (open it in a browser)", highlight=False)


@list_app.command("suites")
def list_suites():
    """The task suites (suites/*.yaml) with their groups and task counts."""
    from omp_bench.sweep import suites

    table = Table(title="suites")
    for col in ("suite", "tasks", "groups", "description"):
        table.add_column(col, no_wrap=col != "description")  # a group list read whole; the description wraps
    for name in suites.available_suites():
        s = suites.load_suite(name)
        groups = ", ".join(f"{g} {len(ts)}" for g, ts in s.groups.items())
        table.add_row(name, str(len(s.tasks)), groups, s.description)
    _wide().print(table)


def _list_yaml_files(kind: str):
    from omp_bench.core import config, resources

    table = Table(title=f"{kind}s ({resources.USER_FOLDERS_ENV} folders first, then the shipped ones)")
    for col in (kind, "from", "description"):
        table.add_column(col)
    for name in resources.names(kind):
        path = resources.find(kind, name)
        origin = "shipped" if path.is_relative_to(resources.suites_dir()) else str(path.parent)
        description = config.load_yaml(path).get("description", "")
        table.add_row(name, origin, " ".join(str(description).split()))
    console.print(table)


@list_app.command("profiles")
def list_profiles():
    """The protocol profiles (suites/profiles/*.yaml and the user's folders)."""
    _list_yaml_files("profile")


@list_app.command("grids")
def list_grids():
    """The ablation grids (suites/ablations/*.yaml and the user's folders)."""
    _list_yaml_files("grid")


@app.command()
def show(task: str = typer.Option(..., help="Task name, e.g. adroit-door (omp-bench list tasks)."),
         out: Path = typer.Option(Path("pc.png"), help="Image file to write (png, pdf, svg, jpg)."),
         seed: int = typer.Option(0, help="Episode seed."),
         points: int = typer.Option(1024, min=1, help="Points in the cloud."),
         steps: int = typer.Option(0, min=0, help="Expert steps taken before the picture."),
         image_size: Optional[int] = typer.Option(None, min=1, help="Camera resolution (default: the family's).")):
    """Draw one observation: the camera image beside three views of its point cloud."""
    from omp_bench.tools.show import show as show_fn

    preflight.file_path(out, "--out")
    with console.status(f"rendering {task} ..."):
        path = show_fn(task, out, seed=seed, points=points, steps=steps, image_size=image_size)
    console.print(f"wrote {path}")


@experts_app.command("install")
def experts_install(from_: Optional[Path] = typer.Option(None, "--from", help="Copy from this folder instead of "
                                                         "downloading (it holds <task>-v0.pickle files).")):
    """Install the DAPG Adroit experts into the cache, checking their pinned SHA-256 before anything is written."""
    from omp_bench.envs import experts

    if from_ is not None and not from_.is_dir():
        raise UserError(f"--from {from_} is not a folder (it should hold <task>-v0.pickle files)")
    where = str(from_) if from_ else f"{experts.REPOSITORY}@{experts.COMMIT[:7]}"
    with console.status(f"installing the DAPG experts from {where} ..."):
        paths = experts.install(from_)
    for p in paths:
        console.print(f"installed {p} (SHA-256 verified)")


@experts_app.command("report")
def experts_report(episodes: int = typer.Option(5, min=1, help="Seeded episodes per task (seeds 0..N-1)."),
                   tasks_: Optional[str] = typer.Option(None, "--tasks", help="Comma-separated tasks (default: "
                                                        "all 50 Meta-World + 3 Adroit)."),
                   doc: Path = typer.Option(Path("docs/experts.md"), help="Markdown file to write the table into."),
                   write: bool = typer.Option(True, help="Write the table into --doc (else print only).")):
    """Measure every expert's success over seeded episodes; write the table into docs/experts.md."""
    import platform
    import time

    from omp_bench.tools import expert_report
    from omp_bench.envs import tasks

    if write:
        preflight.file_path(doc, "--doc")
    names = [t.strip() for t in tasks_.split(",") if t.strip()] if tasks_ else expert_report.all_task_names()
    for t in names:
        tasks.get(t)
    rows = []
    for i, t in enumerate(names, 1):
        with console.status(f"[{i}/{len(names)}] {t}: {episodes} expert episodes ..."):
            rows.append(expert_report.measure(t, episodes))
        r = rows[-1]
        console.print(f"{t}: success {r.success_rate:.0%}, accepted {r.accepted}/{r.episodes}, "
                      f"{r.seconds_per_episode:.1f} s/episode")
    note = (f"Measured by `omp-bench experts report --episodes {episodes}` on {time.strftime('%Y-%m-%d')}, "
            f"{platform.machine()} CPU ({os.cpu_count()} cores), one thread; 200-step episodes (Adroit: 100 "
            "decisions of 2 simulator steps), seeds 0..N-1; Meta-World stepped without rendering (its experts read the "
            "state); v2 CI floor: the success Meta-World's v2-era CI required of each expert (a floor, on mujoco-py).")
    if write:
        expert_report.write_report(rows, doc, note)
        console.print(f"wrote the table into {doc}")
    else:
        print(expert_report.markdown_table(rows))


def _list_of(value: str, kind: type, what: str) -> list:
    try:
        return [kind(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"{what}: expected a comma-separated list of {kind.__name__}s, got {value!r}") from None


PRELIM_OUT = Path("results/prelim")


@prelim_app.command("starvation")
def prelim_starvation(out: Path = typer.Option(PRELIM_OUT, help="Folder for starvation.md/.json and the figure."),
                      magnitudes: str = typer.Option("1.0,0.01", help="Target magnitudes rho*."),
                      directions: int = typer.Option(5, help="Target directions (one path each)."),
                      steps: int = typer.Option(1000, help="Gradient steps (the paper: 1,000)."),
                      optimizer: str = typer.Option("sgd", help="sgd (the paper's gradient descent) or adam."),
                      lr: float = typer.Option(0.005, help="Learning rate, the same for both losses."),
                      lambda_da: float = typer.Option(1.0, help="Weight of directional alignment."),
                      init_norm: float = typer.Option(1.0, help="Start vector: init_norm * (1, 0)."),
                      threshold: float = typer.Option(5.0, help="Angular error (deg) counted as converged."),
                      window: int = typer.Option(100, help="Steps over which the starvation ratio is taken."),
                      seed: int = typer.Option(0, help="Seed of the target directions.")):
    """Gradient starvation: a 2-D vector regressed to targets of magnitude 1.0 and 0.01, MSE vs MSE + DA."""
    import torch

    from omp_bench.prelim import starvation

    torch.set_num_threads(1)
    s = starvation.StarvationSettings(magnitudes=tuple(_list_of(magnitudes, float, "--magnitudes")),
                                      directions=directions, steps=steps, optimizer=optimizer, lr=lr,
                                      lambda_da=lambda_da, init_norm=init_norm, threshold_deg=threshold,
                                      window=window, seed=seed)
    preflight.folder_path(out, "--out")
    files = starvation.write(starvation.run(s), out)
    print(files[0].read_text())
    console.print("wrote " + ", ".join(map(str, files)))


@prelim_app.command("spectral")
def prelim_spectral(out: Path = typer.Option(PRELIM_OUT, help="Folder for the table, JSON and figure."),
                    variant: str = typer.Option("action-time", help="action-time: policies whose chunk is the sines "
                                                "(App. C.2.1); flow-time: the sines over the flow time regressed, "
                                                "MeanFlow through the inverse transform (App. C.1.1, Fig. 2a)."),
                    budgets: str = typer.Option("200,1000,2000", help="Training steps at which to measure."),
                    time_embed: str = typer.Option("sinusoidal", help="How tau, t, r enter: sinusoidal or raw."),
                    methods_: Optional[str] = typer.Option(None, "--methods", help="action-time: flow, meanflow, "
                                                           "omp (all by default); flow-time: flow, meanflow."),
                    derivative: str = typer.Option("dde", help="action-time: du/dt of MeanFlow and OMP, dde or jvp."),
                    batch: Optional[int] = typer.Option(None, help="Samples per training step (32 trajectories; "
                                                        "flow-time: 256 times)."),
                    lr: float = typer.Option(1e-3, help="Adam learning rate (all methods)."),
                    hidden: Optional[int] = typer.Option(None, help="MLP width (64; flow-time: 128)."),
                    layers: int = typer.Option(3, help="MLP layers."),
                    horizon: int = typer.Option(32, help="action-time: samples per 1 s trajectory."),
                    flow_steps: int = typer.Option(10, help="action-time: Euler steps of the vanilla policy."),
                    lambda_da: float = typer.Option(1.0, help="action-time: OMP's weight of directional alignment."),
                    seed: int = typer.Option(0, help="Seed of weights, data and noise."),
                    name: Optional[str] = typer.Option(None, help="File stem (default spectral[-raw], "
                                                       "spectral-flow-time[-raw]).")):
    """Magnitude response |H(f)| of vanilla flow matching, MeanFlow and OMP trained on a sum of sines."""
    import torch

    torch.set_num_threads(1)
    common = {"budgets": tuple(_list_of(budgets, int, "--budgets")), "time_embed": time_embed, "lr": lr,
              "layers": layers, "seed": seed}
    common.update({k: v for k, v in (("batch", batch), ("hidden", hidden)) if v is not None})
    if methods_ is not None:
        common["methods"] = tuple(m.strip() for m in methods_.split(",") if m.strip())
    if variant == "flow-time":
        from omp_bench.prelim import spectral_flowtime as experiment

        s = experiment.FlowTimeSettings(**common)
        stem = "spectral-flow-time"
    elif variant == "action-time":
        from omp_bench.prelim import spectral as experiment

        s = experiment.SpectralSettings(**common, derivative=derivative, horizon=horizon, flow_steps=flow_steps,
                                        lambda_da=lambda_da)
        stem = "spectral"
    else:
        raise UserError(f"unknown --variant {variant!r}; allowed: action-time, flow-time")
    s.validate()
    preflight.folder_path(out, "--out")

    def progress(method, step, r):
        console.print(f"{method:9s} {step:6d} steps  |H| " + " ".join(f"{r['H'][f]:.2f}" for f in s.freqs)
                      + f"  ({r['seconds']:.0f} s)", highlight=False)

    stem = name or (stem if time_embed == "sinusoidal" else f"{stem}-{time_embed}")
    files = experiment.write(experiment.run(s, progress), out, stem)
    print(files[0].read_text())
    console.print("wrote " + ", ".join(map(str, files)))


@app.command("run")
def run_sweep(suite: Optional[str] = typer.Option(None, help="Task suite (omp-bench list suites), e.g. "
                                                   "metaworld-hard, or the path of a YAML file."),
              tasks_: Optional[str] = typer.Option(None, "--tasks", help="Comma-separated tasks (instead of, or "
                                                   "within, --suite)."),
              datasets: Optional[str] = typer.Option(None, "--datasets", help="Comma-separated zarr datasets "
                                                     "without a simulator, each a task named after its file "
                                                     "(with --no-eval; docs/data.md)."),
              no_eval: bool = typer.Option(False, "--no-eval", help="Never evaluate (eval.enabled=false)."),
              methods_: str = typer.Option(..., "--methods", help="Comma-separated methods (a plugin as "
                                           "module:Class too), or 'all'."),
              seeds: str = typer.Option("0,10,20", help="Comma-separated run seeds."),
              profile: str = typer.Option("paper", help="Protocol profile (omp-bench list profiles): paper, "
                                          "quick, smoke, or the path of a YAML file."),
              grid: Optional[str] = typer.Option(None, help="Ablation grid (omp-bench list grids): loss, "
                                                 "epsilon, horizon, or the path of a YAML file."),
              set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a setting for every run: "
                                                       "section.key=value (repeatable)."),
              results: Path = typer.Option(RESULTS, "--results", help="Results folder."),
              experiment: Optional[str] = typer.Option(None, help="Experiment folder name (default: the suite, "
                                                       "the grid and a non-paper profile)."),
              dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan; run nothing."),
              workers: Optional[int] = typer.Option(None, help="Runs at once (default: one per GPU, else 1; "
                                                    "Slurm: the array parallelism)."),
              executor: str = typer.Option("local", help="local, slurm (submitit) or ray."),
              partition: Optional[str] = typer.Option(None, help="Slurm partition."),
              time_min: Optional[int] = typer.Option(None, "--time", help="Slurm time limit per run, minutes "
                                                     "(a run past it is requeued and resumes)."),
              gpus: Optional[int] = typer.Option(None, help="GPUs per run (slurm, ray): 0 or 1 (a run trains on "
                                                 "one)."),
              cpus: Optional[int] = typer.Option(None, help="CPUs per run, the torch threads it trains with "
                                                 "(slurm: default 2, ray: default 1)."),
              mem: Optional[int] = typer.Option(None, "--mem", help="Slurm: host memory per run, GB (default: "
                                                "what a resume of the largest run needs; --dry-run prints it)."),
              slurm_option: Optional[List[str]] = typer.Option(None, "--slurm-option", help="Any other sbatch "
                                                               "option, KEY=VALUE without the dashes (repeatable): "
                                                               "account=mylab, qos=high, constraint=a100."),
              cluster: Optional[str] = typer.Option(None, help="submitit cluster: slurm (default), local or debug "
                                                    "(try the Slurm path without Slurm)."),
              ray_address: Optional[str] = typer.Option(None, help="Ray cluster address (default: start Ray "
                                                        "here)."),
              no_wait: bool = typer.Option(False, "--no-wait", help="Slurm: submit and return; follow with "
                                           "omp-bench status."),
              logger: Optional[List[str]] = typer.Option(None, "--logger", help=LOGGER_HELP),
              tensorboard: bool = typer.Option(False, help="The same as --logger tensorboard.")):
    """Run a sweep: suite x methods x seeds (x grid). Finished runs are skipped, unfinished ones resume."""
    import time

    from omp_bench.core import budget, config
    from omp_bench.sweep import executors, launcher, progress
    from omp_bench.sweep import sweeper as sweep

    t0 = time.perf_counter()
    # every option at planning, so --dry-run reports a bad one too
    executors.check(executor, workers, time_min=time_min, cpus=cpus, gpus=gpus, slurm_options=slurm_option,
                    mem_gb=mem)
    if no_wait and executor != "slurm":
        raise UserError(f"--no-wait applies to --executor slurm only, not {executor!r}")
    from omp_bench.run import loggers

    names = loggers.check([*(logger or []), *(["tensorboard"] if tensorboard else [])])
    spec = sweep.SweepSpec(methods=_methods_arg(methods_), seeds=_ints(seeds), suite=suite,
                           tasks=[t.strip() for t in tasks_.split(",") if t.strip()] if tasks_ else None,
                           profile=profile, grid=grid, overrides=config.parse_set(set_), results=results,
                           experiment=experiment, evaluate=not no_eval,
                           datasets=[d.strip() for d in datasets.split(",") if d.strip()] if datasets else None)
    runs = sweep.plan(spec)
    sweep.check_inputs(runs, local=executor == "local")  # elsewhere the runs' machines must have the device
    actions = {r.rel: sweep.action_of(r) for r in runs}
    n = {a: sum(1 for x, _ in actions.values() if x == a) for a in ("run", "resume", "skip", "conflict")}
    line = (f"{len(runs)} runs in {results / spec.experiment_name()}: {n['run']} to run, {n['resume']} to resume, "
            f"{n['skip']} done (skipped), {n['conflict']} refused")
    costs = budget.sweep_budget((r.template, r.task) for r in runs)
    mem_gb = mem if mem is not None else budget.slurm_mem_gb(
        costs.resume_host_bytes if gpus is None or gpus > 0 else costs.resume_host_bytes_cpu)
    if dry_run:
        _print_plan(runs, actions, spec)
        console.print(f"{line}  [dim](planned in {time.perf_counter() - t0:.2f} s)[/]", highlight=False)
        _print_budget(costs, mem_gb if executor == "slurm" else None, mem is None)
        return
    exe = executors.make(executor, workers=workers, folder=results / spec.experiment_name() / ".submitit",
                         loggers=tuple(names), partition=partition, time_min=time_min, gpus=gpus,
                         cpus=cpus, cluster=cluster, address=ray_address, slurm_options=slurm_option,
                         mem_gb=mem_gb)
    console.print(f"{line}; executor {executor}", highlight=False)
    summary = launcher.execute(runs, spec, exe, progress.LiveProgress(spec.experiment_name(), console),
                               wait=not no_wait)
    if no_wait:
        console.print(f"submitted {len(summary.job_ids)} jobs ({', '.join(summary.job_ids[:3])}...); "
                      f"follow with: omp-bench status --results {results} --experiment {spec.experiment_name()}")
        return
    for rel, message in {**summary.errors, **summary.conflicts}.items():
        console.print(f"[red]{rel}[/]: {message}", highlight=False)
    console.print(f"{summary.count('done')} done, {summary.count('failed')} failed, "
                  f"{summary.count('stopped')} stopped, {summary.count('busy')} busy elsewhere, "
                  f"{summary.skipped} skipped, {len(summary.conflicts)} refused in {summary.seconds:.0f} s "
                  f"(omp-bench status --experiment {spec.experiment_name()})", highlight=False)
    if not summary.ok:
        raise typer.Exit(1)


def _print_budget(costs, mem_gb: int | None, mem_default: bool) -> None:
    """The disk the sweep's run folders take and the host memory a resume needs (omp_bench.core.budget)."""
    from omp_bench.core.budget import size

    big = costs.largest
    if not costs.runs:
        return
    console.print(
        f"disk per run (the largest, {big.parameters / 1e6:.1f} M parameters): at the end {size(big.final_bytes)}"
        + (f" ({size(big.final_worst_bytes)} when its last evaluation is not among its top {big.kept_policies})"
           if big.final_worst_bytes != big.final_bytes else "")  # a run without evaluation keeps its last
        + f", up to {size(big.running_bytes)} while it runs (latest.pt {size(big.latest_bytes)}, rewritten through a "
        f"copy)", highlight=False)
    console.print(
        f"disk for the sweep: {size(costs.final_bytes)} at the end ({size(costs.final_worst_bytes)} at most) for "
        f"{costs.runs} runs, and up to {size(costs.in_progress_bytes)} more for each run in progress",
        highlight=False)
    slurm = (f"; Slurm --mem {mem_gb}G per run" + (" (the default from this estimate; --mem to change)"
                                                  if mem_default else "")) if mem_gb else ""
    console.print(f"host memory: a resume reads {size(big.latest_bytes)} (latest.pt) into host memory: "
                  f"{size(costs.resume_host_bytes)} per run on a GPU, {size(costs.resume_host_bytes_cpu)} on the "
                  f"CPU{slurm}", highlight=False)


def _print_plan(runs, actions, spec) -> None:
    """One row per method / variant / task, its seeds with what the sweep would do with each."""
    from rich.markup import escape

    style = {"run": "cyan", "resume": "yellow", "skip": "green", "conflict": "magenta"}
    title = (f"plan: {spec.experiment_name()} (profile {spec.profile}"
             + (f", grid {spec.grid}" if spec.grid else "") + ")")
    table = Table(title=title, caption=escape(f"folders: {spec.results / spec.experiment_name()}/<method>"
                                              f"[/<variant>]/<task>/seed<k>; run = new, skip = done"))
    cols = ["method"] + (["variant"] if spec.grid else []) + ["task", "epochs", "seeds"]
    for col in cols:
        table.add_column(col, justify="right" if col == "epochs" else "left", no_wrap=True)
    rows: dict[tuple, list] = {}
    for r in runs:
        rows.setdefault((r.method, r.variant, r.task, r.epochs), []).append(r)
    for (method, variant, task, epochs), group in rows.items():
        seeds = "  ".join(f"{r.seed} [{style[actions[r.rel][0]]}]{actions[r.rel][0]}[/]" for r in group)
        table.add_row(method, *([variant] if spec.grid else []), task, str(epochs), seeds)
    _wide().print(table)
    for rel, (action, message) in actions.items():
        if message:
            console.print(f"[magenta]{rel}[/]: {message}", highlight=False)


@app.command()
def status(results: Path = typer.Option(RESULTS, "--results", help="Results folder."),
           experiment: Optional[str] = typer.Option(None, help="One experiment (default: all)."),
           all_: bool = typer.Option(False, "--all", help="List every run, not only running / failed ones.")):
    """Where sweeps stand: runs queued / running / done / failed per experiment, the running runs' epoch and last
    success, an ETA."""
    from omp_bench.sweep import progress

    _wide().print(progress.render(progress.collect(results, experiment), show_all=all_))


def _wide() -> Console:
    """The console, or, when the output is piped (a log, a file), one wide enough for whole run names."""
    return console if console.is_terminal else Console(width=max(console.width, 140))


@app.command("reeval")
def eval_cmd(run: Path = typer.Option(..., "--run", help="Run folder."),
             episodes: int = typer.Option(100, min=1, help="Fresh seeded episodes."),
             checkpoint: str = typer.Option("best", help="best (the best training evaluation), last, or top5 (each "
                                            "of the top-5 checkpoints kept by train.keep_top_k)."),
             video: int = typer.Option(0, "--video", help="Write the first K episodes as MP4 beside the JSON."),
             device: Optional[str] = typer.Option(None, help="cuda, cpu ... (default: the run's device setting)."),
             workers: Optional[int] = typer.Option(None, help="Environment worker processes (default: the run's "
                                                                "eval.workers; auto: one per core).")):
    """Re-evaluate a run's fixed checkpoint on fresh seeds; writes RUN/reeval-<checkpoint>.json."""
    from omp_bench.run import reeval

    stopping.stop_on_signals()  # SIGINT/SIGTERM: the environments and their workers closed, exit 130
    with console.status(f"re-evaluating {run} ({checkpoint}) ...") as st:
        result = reeval.reevaluate(run, episodes, checkpoint, device,
                                   progress=lambda k, n: st.update(f"re-evaluating {run}: {k}/{n} episodes"),
                                   videos=video, workers=workers)
    seeds = f"{result['seeds'][0]}..{result['seeds'][-1]}"
    where = f"on {result['environment']['device_name']}; wrote {rundir.reeval_file(run, checkpoint)}"
    if checkpoint == reeval.TOP:
        for r in result["checkpoints"]:
            console.print(f"  epoch {r['checkpoint_epoch']}: logged {r['checkpoint_success_rate']:.1%}, "
                          f"fresh {r['success_rate']:.1%}", highlight=False)
        console.print(f"top-5 checkpoints re-evaluated: mean success {result['success_rate']:.1%} over "
                      f"{result['episodes']} fresh episodes each (seeds {seeds}) beside the logged top-5 "
                      f"{result['logged_top5']:.1%} {where}", highlight=False)
    else:
        console.print(f"{checkpoint} checkpoint (epoch {result['checkpoint_epoch']}): success "
                      f"{result['success_rate']:.1%} over {result['episodes']} fresh episodes (seeds {seeds}) "
                      f"{where}", highlight=False)
    if video:
        console.print(f"videos: {run}/reeval-{checkpoint}*-seed*.mp4 ({video} per checkpoint)", highlight=False)


@app.command("export")
def export_cmd(run: Path = typer.Argument(..., help="Run folder (one whose training finished: it has export/)."),
               onnx: bool = typer.Option(False, "--onnx", help="Write export/policy.onnx: the sampler as an ONNX "
                                         "graph (the noise an input), checked against torch with onnxruntime.")):
    """Export a finished run's policy in another format (train already writes export/model.safetensors)."""
    if not onnx:
        raise UserError("omp-bench export writes one format: --onnx (train already writes export/model.safetensors)")
    rundir.require_export(run)  # refused before torch loads
    from omp_bench.model import onnx_export

    with console.status(f"exporting {run} to ONNX and checking it against torch ..."):
        record = onnx_export.export_run(run)
    console.print(f"wrote {rundir.export_dir(run) / rundir.EXPORT_ONNX} ({record['bytes'] / 1e6:.1f} MB, "
                  f"{record['method']}, NFE {record['nfe']}): onnxruntime matches torch to max |error| "
                  f"{record['max_abs_error']:.2e} (tolerance {record['tolerance']:g}) on {record['windows']} "
                  f"observation windows of {record['dataset']}; "
                  f"{rundir.export_dir(run) / rundir.EXPORT_ONNX_CHECK}", highlight=False)


app.command("eval", hidden=True)(eval_cmd)  # its name before it matched its module and its reeval-*.json


def main() -> None:
    try:
        app(standalone_mode=True)
    except UserError as exc:
        from rich.markup import escape  # a message may hold brackets: pip install 'omp-bench[ray]'

        Console(stderr=True).print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        Console(stderr=True).print("interrupted; run the same command again to resume")
        sys.exit(130)
    except stopping.Stopped as exc:  # train's SIGINT or SIGTERM, recorded in the run's status.json
        Console(stderr=True).print(f"stopped by {exc}; run the same command again to resume", highlight=False)
        sys.exit(stopping.EXIT_STOPPED)


if __name__ == "__main__":
    main()
