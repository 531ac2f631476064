"""`make gpu-check`: the first thing to run on a lab's GPU machine, and the report to send back.

One row per check, each in a fresh subprocess (its own CUDA context and caching allocator: no row's peak memory
starts from another row's cache or still-alive optimiser), each printed with its goal and met / not met:

- train-step:METHOD:fp32|bf16  a few paper-profile training steps (the run's own train_step on a synthetic batch):
                               seconds a step, peak allocated and reserved memory; goal: finite losses
- resume                       a child trains 2 steps, writes latest.pt with the run's own save_checkpoint and is
                               killed; this process builds the run afresh, restores it (train.restore) and takes one
                               more step; goal: no crash, every tensor the step reads on the run's device
- host-syncs                   host waits in one steady-state training step per method (bench syncs; on a CPU
                               the meta device stands in for CUDA); goal: at most 1
- egl-device                   the EGL device MuJoCo renders on (envs.egl_device), and a rendered frame; goal: on
                               CUDA, the EGL device that is the run's GPU
- dde-precision                OMP-DDE's du/dt against a float64 reference under the step's fp32, TF32 and bf16
                               (the GPU's own; emulated TF32 on a CPU), both objective.dde_precision values; goal:
                               fp32's error at eps 5e-3 below 1e-2
- disk                         latest.pt as a run writes it against core/budget.py's estimate (what run --dry-run
                               prints), and a paper-size run's end state; goal: within 5%, at most 3 GB
- latency, dudt-speed          the latency profiler against its floor and the du/dt step comparison (issue 16)

It exits 1 when a row is not met (after writing the report, which says why), 0 otherwise. Without CUDA it says
"no CUDA" and runs the same rows on the CPU at the smoke size (labelled CPU: no GPU number). The report (results/bench/gpu_check.md) carries the device, the versions and how each number was obtained.

    python -m omp_bench.bench.gpu_check [--out results/bench/gpu_check.md] [--device cpu --profile smoke]
                                        [--rows resume,egl-device]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from omp_bench.core.imports import own_module_command

METHODS = ("omp-jvp", "omp-dde", "mp1", "flowpolicy", "dp3")
TASK = "metaworld-reach"
CPU_PROFILE = "smoke"  # the size of the CPU rows where there is no CUDA
ROW_TIMEOUT_S = 1800


@dataclass
class Options:
    device: str
    profile: str
    steps: int
    rounds: int
    batch: int | None = None
    points: int | None = None


@dataclass
class Row:
    name: str
    goal: str
    met: bool | None  # None: measured, without a goal
    value: str  # the numbers, in one line
    how: str  # how they were obtained
    details: str = ""  # Markdown below the summary
    seconds: float = 0.0


# -- the rows ---------------------------------------------------------------------------------------------------
def _setup(method: str, o: Options, amp: bool = False):
    """The profile's policy on the device with the run's optimiser, schedule and EMA, and a synthetic batch."""
    import torch

    from omp_bench.bench.profiling import build, synthetic_batch
    from omp_bench.core.config import resolve
    from omp_bench.run.step import optimisation

    torch.set_num_threads(1)
    cfg = resolve(method, TASK, 0, o.profile, {"train": {"amp": amp}})
    policy = build(cfg, o.device)
    batch = synthetic_batch(cfg, o.batch or cfg.train.batch_size, o.points or cfg.env.points, o.device)
    optimizer, scheduler, ema = optimisation(cfg, policy, total_steps=10**6)
    return cfg, policy, batch, optimizer, scheduler, ema


def _step(cfg, policy, batch, optimizer, scheduler, ema) -> float:
    from omp_bench.run.step import train_step

    return float(train_step(policy, batch, optimizer, scheduler, ema, cfg.train.grad_clip, amp=cfg.train.amp)["loss"])


def _sizes(cfg, batch) -> str:
    cloud = batch["obs"]["point_cloud"]
    return (f"{cfg.profile} profile (UNet {tuple(cfg.network.down_dims)}), synthetic batch {cloud.shape[0]} x "
            f"{cloud.shape[2]} points")


def train_step_row(method: str, precision: str, o: Options) -> tuple:
    import torch

    from omp_bench.bench.profiling import sync

    cfg, *state = _setup(method, o, amp=precision == "bf16")
    cuda = o.device.startswith("cuda")
    losses = [_step(cfg, *state)]  # warm-up: allocates gradients and optimiser state
    sync(o.device)
    if cuda:
        torch.cuda.reset_peak_memory_stats(o.device)
    t0 = time.perf_counter()
    losses += [_step(cfg, *state) for _ in range(o.steps)]
    sync(o.device)
    seconds = (time.perf_counter() - t0) / o.steps
    value = f"{seconds:.3f} s/step; loss {losses[0]:.4g} -> {losses[-1]:.4g}"
    if cuda:
        value += (f"; peak allocated {torch.cuda.max_memory_allocated(o.device) / 2**20:.0f} MB, reserved "
                  f"{torch.cuda.max_memory_reserved(o.device) / 2**20:.0f} MB")
    how = (f"{o.steps} synchronised steps after one warm-up, the run's train_step (AdamW, cosine schedule, EMA"
           f"{', bf16 autocast' if cfg.train.amp else ''}), {_sizes(cfg, state[1])}"
           + ("; torch.cuda.max_memory_* after a reset past the warm-up" if cuda else ""))
    return all(math.isfinite(x) for x in losses), value, how, ""


RESUMED = "omp-dde"  # the paper's method: its resume is the one every requeue of the study takes


def write_checkpoint_and_wait(path: str, o: Options) -> None:
    """The resume row's child: 2 training steps, latest.pt written as a run writes it, then wait to be killed."""
    import torch

    from omp_bench.run.train import save_checkpoint

    cfg, policy, batch, optimizer, scheduler, ema = _setup(RESUMED, o)
    for _ in range(2):
        _step(cfg, policy, batch, optimizer, scheduler, ema)
    save_checkpoint(Path(path), policy, ema, optimizer, scheduler, torch.Generator().manual_seed(0), epoch=1, step=2,
                    last_eval=0, best=0.0)
    print("SAVED", flush=True)
    time.sleep(3600)


def resume_row(o: Options) -> tuple:
    import signal
    import tempfile

    import torch

    from omp_bench.run import train

    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        latest = Path(tmp) / "latest.pt"
        child = subprocess.Popen([*own_module_command("omp_bench.bench.gpu_check"), "--write-checkpoint",
                                  str(latest), *_option_args(o)], stdout=subprocess.PIPE, text=True)
        try:
            said = child.stdout.readline().strip()
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait()
        if said != "SAVED":
            return False, f"the training child ended without writing latest.pt (exit {child.returncode})", "", ""
        cfg, policy, batch, optimizer, scheduler, ema = _setup(RESUMED, o)
        ck = train.load_checkpoint(latest)  # to the CPU, as a run reads it
    train.restore(ck, policy, ema, optimizer, scheduler, torch.Generator(), cfg.train.optimizer_impl)
    loss = _step(cfg, policy, batch, optimizer, scheduler, ema)
    device = policy.device
    wrong = [name for name, t, like in train.tensors_the_next_step_touches(policy, ema, optimizer)
             if (t.device, t.dtype) != (like.device, like.dtype) or t.device.type != device.type]
    steps = {int(s["step"]) for s in optimizer.state.values()}
    met = not wrong and math.isfinite(loss) and steps == {3}
    value = (f"resumed and stepped on {device}: loss {loss:.4g}, Adam step {sorted(steps)}; "
             + (f"{len(wrong)} tensors off the device (first: {wrong[0]})" if wrong else "every tensor on the device"))
    how = (f"{RESUMED}, {_sizes(cfg, batch)}; a child process trained 2 steps, wrote latest.pt (run/train.py "
           f"save_checkpoint) and was killed with SIGKILL; here: read to the CPU (load_checkpoint), train.restore, one "
           f"train_step; checked: weights, buffers, EMA shadow and copy, optimiser state (train."
           f"tensors_the_next_step_touches)")
    return met, value, how, ""


def host_syncs_row(o: Options) -> tuple:
    from omp_bench.bench import host_syncs

    device = o.device if o.device.startswith("cuda") else "meta"  # the meta device stands in for CUDA on a CPU
    counts = {m: host_syncs.step_syncs(m, device, o.profile, batch=o.batch or 8, points=o.points or 64)
              for m in METHODS}
    value = ", ".join(f"{m} {r.per_step}" for m, r in counts.items()) + " per step"
    how = (f"bench syncs (bench/host_syncs.py): the host waits of a steady-state step (the sampler's batch, then "
           f"train_step) on {device}{' (a CUDA stand-in: shapes without data)' if device == 'meta' else ''}, "
           f"{o.profile} profile; what they were: " + "; ".join(f"{m}: {r.events}" for m, r in counts.items()))
    return max(r.per_step for r in counts.values()) <= 1, value, how, ""


DDE_EPSILONS = (5e-3, 1e-3, 1e-4)
SMALL_UNET = (32, 64, 128)  # off the paper profile: the paper UNet's architecture at the smoke profile's widths


def dde_precision_row(o: Options) -> tuple:
    from omp_bench.bench import dde_precision

    widths = dde_precision.PAPER_UNET["down_dims"] if o.profile == "paper" else SMALL_UNET
    c = dde_precision.case(widths, batch=8, device=o.device)
    rows = dde_precision.table(c, DDE_EPSILONS)
    at = DDE_EPSILONS[0]
    fp32 = {r["step"]: r[at].dudt for r in rows if r["dde_precision"] == "fp32"}
    inherit = {r["step"]: r[at].dudt for r in rows if r["dde_precision"] == "inherit"}
    value = (f"du/dt relative error at eps {at:g}, dde_precision fp32: "
             + ", ".join(f"{k} {v:.2g}" for k, v in fp32.items()) + "; inherit: "
             + ", ".join(f"{k} {v:.2g}" for k, v in inherit.items()))
    tf32 = "the GPU's own TF32 and bf16" if o.device.startswith("cuda") else \
        "TF32 emulated (operands rounded to 10 mantissa bits), real CPU bf16 autocast"
    how = (f"bench dde-precision (bench/dde_precision.py): OMP-DDE's du/dt against forward-mode AD of a float64 copy "
           f"of the UNet {tuple(widths)} (cuDNN form, random weights, batch 8 moving samples), step precision "
           f"fp32 / tf32 (train.tf32 null) / bf16 (train.amp) x objective.dde_precision; {tf32}")
    return all(v < 1e-2 for v in fp32.values()), value, how, dde_precision.markdown(rows, DDE_EPSILONS)


def disk_row(o: Options) -> tuple:
    import tempfile

    import torch

    from omp_bench.core import budget
    from omp_bench.core.config import resolve
    from omp_bench.run.train import save_checkpoint

    cfg, policy, batch, optimizer, scheduler, ema = _setup(RESUMED, o)
    _step(cfg, policy, batch, optimizer, scheduler, ema)  # AdamW's moments exist from the first step
    estimate = budget.run_budget(cfg)
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        latest = Path(tmp) / "latest.pt"
        save_checkpoint(latest, policy, ema, optimizer, scheduler, torch.Generator(), epoch=1, step=1, last_eval=0,
                        best=0.0)
        written = latest.stat().st_size
    paper = budget.run_budget(resolve(RESUMED, TASK, 0, "paper"))
    ratio = written / estimate.latest_bytes
    size = budget.size
    host = estimate.resume_host_bytes if o.device.startswith("cuda") else estimate.resume_host_bytes_cpu
    value = (f"latest.pt {size(written)} written, {size(estimate.latest_bytes)} estimated (x{ratio:.3f}); a "
             f"{cfg.profile} run: {size(estimate.running_bytes)} at most while it runs, {size(estimate.final_bytes)} "
             f"at the end, a resume on {o.device} needs {size(host)} of host memory; a paper-size run ends at "
             f"{size(paper.final_bytes)} (estimate)")
    how = (f"{RESUMED}, {_sizes(cfg, batch)}: one training step, then latest.pt written by the run's save_checkpoint "
           f"and measured, against core/budget.py's run_budget of the same config (what `omp-bench run --dry-run` "
           f"prints); the paper-size end state is budget's estimate (a real paper-size run: "
           f"OMP_BENCH_PAPER_SIZE_TESTS=1 pytest tests/run/test_paper_size.py)")
    return abs(ratio - 1) <= 0.05 and paper.final_bytes <= 3 * 10 ** 9, value, how, ""


# a red box seen from the front, lit, on black: the middle pixel is red where rendering works
SCENE = ("<mujoco><worldbody><light pos='0 0 3'/><camera name='front' pos='0 -1 0' xyaxes='1 0 0 0 0 1'/>"
         "<geom type='box' size='.2 .2 .2' rgba='1 0 0 1'/></worldbody></mujoco>")


def egl_device_row(o: Options) -> tuple:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from omp_bench.envs import egl_device

    record = egl_device.choose(o.device)  # what a run on this device chooses, in this fresh process
    try:
        listed = ", ".join(f"{e} -> {'none' if c is None else f'cuda {c}'}" for e, c in egl_device.egl_devices())
    except Exception as exc:
        listed = f"not listed ({type(exc).__name__}: {exc})"
    import mujoco

    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 64, 64) as renderer:
        renderer.update_scene(data, camera="front")
        frame = renderer.render()
    red, green, _ = (int(c) for c in frame[32, 32])
    rendered = red > green + 50 and not frame[0, 0].any()  # the red box in the middle of a black background
    on_gpu = record["egl_device"] is not None or not o.device.startswith("cuda")
    value = (f"EGL device {record['egl_device'] if record['egl_device'] is not None else '(MuJoCo chose)'} for "
             f"{o.device}; {record['how']}; frame {'rendered' if rendered else 'NOT rendered'}")
    how = (f"envs.egl_device.choose as train_run calls it, then a 64x64 frame of a red box through mujoco.Renderer "
           f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}); EGL devices: {listed}")
    return bool(rendered and on_gpu), value, how, ""


def latency_row(o: Options) -> tuple:
    from omp_bench.bench import latency, profiling

    rows = latency.measure_floor_latency(list(METHODS), TASK, o.profile, o.device, rounds=o.rounds, warmup=3)
    head = {**profiling.header(o.device, batch=1), "profile": o.profile, "rounds": o.rounds}
    clock = latency.reported_clock(o.device)
    value = ", ".join(f"{r.method} {r.call_ms:.1f} ms" for r in rows if r.clock == clock) + f" a call ({clock})"
    how = f"bench latency: every method's call, encoder and bare UNet forward, {o.rounds} interleaved rounds"
    return None, value, how, profiling.markdown(head, [asdict(r) for r in rows], latency.COLUMNS)


def dudt_speed_row(o: Options) -> tuple:
    from omp_bench.bench import derivatives, profiling

    rows, goals = derivatives.compare_derivative_steps(TASK, o.profile, o.batch or 16, o.points or 512,
                                                       max(2, o.rounds // 10), o.device)
    head = {**profiling.header(o.device), "profile": o.profile}
    value = "; ".join(f"{g.name} / {g.reference} ({g.clock}) {g.ratio:.2f} (at most {g.at_most:.2f})" for g in goals)
    how = "bench derivatives: the training step with each du/dt form on one network, interleaved rounds, paired ratios"
    met = all(g.met for g in goals) if o.profile == "paper" else None  # the goals are the paper network's
    return met, value, how, derivatives.markdown(head, rows, goals)


# name -> (goal, function of Options)
ROWS: dict[str, tuple[str, object]] = {
    **{f"train-step:{m}:{p}": ("finite losses", (lambda m=m, p=p: lambda o: train_step_row(m, p, o))())
       for m in METHODS for p in ("fp32", "bf16")},
    "resume": ("no crash; every tensor of the next step on the run's device; Adam continues at step 3", resume_row),
    "host-syncs": ("at most 1 host synchronisation per training step (issue 20)", host_syncs_row),
    "egl-device": ("a frame rendered; on CUDA, on the EGL device that is the run's GPU", egl_device_row),
    "dde-precision": ("with objective.dde_precision fp32, du/dt error at eps 5e-3 below 1e-2 under fp32, TF32 and "
                      "bf16 steps (issue 20)", dde_precision_row),
    "disk": ("latest.pt as core/budget.py estimates it (within 5%); a finished paper-size run at most 3 GB",
             disk_row),
    "latency": ("measured (no goal)", latency_row),
    "dudt-speed": ("issue 16's paired ratios (set for the paper network on CPU; at another size: measured)",
                   dudt_speed_row),
}


# -- running them ---------------------------------------------------------------------------------------------
def _option_args(o: Options) -> list[str]:
    args = ["--device", o.device, "--profile", o.profile, "--steps", str(o.steps), "--rounds", str(o.rounds)]
    args += ["--batch", str(o.batch)] if o.batch else []
    return args + (["--points", str(o.points)] if o.points else [])


def run_row_here(name: str, o: Options) -> Row:
    import torch

    torch.set_num_threads(1)  # as a run's process trains (train.threads 1), and what the timings are read as
    goal, fn = ROWS[name]
    t0 = time.perf_counter()
    met, value, how, details = fn(o)
    return Row(name, goal, met, value, how, details, round(time.perf_counter() - t0, 1))


def run_row(name: str, o: Options) -> Row:
    """The row in a fresh interpreter; a crash is the row's result (not met, with its last error line)."""
    t0 = time.perf_counter()
    try:
        out = subprocess.run([*own_module_command("omp_bench.bench.gpu_check"), "--row", name, *_option_args(o)],
                             capture_output=True, text=True, timeout=ROW_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return Row(name, ROWS[name][0], False, f"timed out after {ROW_TIMEOUT_S} s", "", "", ROW_TIMEOUT_S)
    for line in out.stdout.splitlines():
        if line.startswith("ROW "):
            return Row(**json.loads(line[4:]))
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    error = lines[-1].strip() if lines else f"exit {out.returncode}"
    return Row(name, ROWS[name][0], False, f"crashed: {error[:300]}", "", "\n".join(["```", *lines[-15:], "```"]),
               round(time.perf_counter() - t0, 1))


def verdict(row: Row) -> str:
    return "measured" if row.met is None else "met" if row.met else "NOT MET"


def report(rows: list[Row], o: Options, no_cuda: str | None) -> str:
    from omp_bench.core import stack as envinfo

    versions = ", ".join(f"{k} {v}" for k, v in envinfo.versions().items())
    if o.device.startswith("cuda"):
        import torch

        memory = torch.cuda.get_device_properties(o.device).total_memory / 2**30
        versions += (f", CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}, "
                     f"{torch.cuda.device_count()} GPU(s), {memory:.0f} GiB")
    lines = [f"# gpu-check ({envinfo.device_name(o.device)})", ""]
    if no_cuda:
        lines += [f"**No CUDA here** ({no_cuda}): every row below ran on the CPU at the {o.profile} size. They are "
                  f"CPU rows of the same checks, not GPU measurements; run `make gpu-check` on a GPU machine.", ""]
    lines += [f"_device: {o.device} ({envinfo.device_name(o.device)}); profile: {o.profile}; task: {TASK}; "
              f"{versions}; each row in a fresh process; written {time.strftime('%Y-%m-%d %H:%M %Z')}_", "",
              "| row | goal | result | value |", "|---|---|---|---|"]
    lines += [f"| {r.name} | {r.goal} | {verdict(r)} | {r.value} |" for r in rows]
    met = sum(r.met is True for r in rows)
    lines += ["", f"{met} of {sum(r.met is not None for r in rows)} goals met.", "", "## How each row was obtained", ""]
    lines += [f"- **{r.name}** ({r.seconds:.0f} s): {r.how or 'see the error'}" for r in rows]
    for r in rows:
        if r.details:
            lines += ["", f"## {r.name}", "", r.details]
    return "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("results/bench/gpu_check.md"))
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu (the same rows, e.g. at smoke size)")
    p.add_argument("--profile", default="paper")
    p.add_argument("--steps", type=int, default=3, help="timed training steps per method and precision")
    p.add_argument("--rounds", type=int, default=50, help="interleaved latency rounds")
    p.add_argument("--batch", type=int, default=None, help="training batch (default: the profile's)")
    p.add_argument("--points", type=int, default=None, help="points per cloud (default: the profile's)")
    p.add_argument("--rows", default=None, help=f"comma-separated rows (default: all): {', '.join(ROWS)}")
    p.add_argument("--row", help=argparse.SUPPRESS)  # one row, in this process (what run_row starts)
    p.add_argument("--write-checkpoint", help=argparse.SUPPRESS)  # the resume row's child
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    o = Options(a.device, a.profile, a.steps, a.rounds, a.batch, a.points)
    if a.write_checkpoint:
        write_checkpoint_and_wait(a.write_checkpoint, o)
        return 0
    if a.row:
        print("ROW " + json.dumps(asdict(run_row_here(a.row, o))), flush=True)
        return 0
    names = [n.strip() for n in a.rows.split(",") if n.strip()] if a.rows else list(ROWS)
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        print(f"gpu-check: unknown row {unknown[0]!r}; allowed: {', '.join(ROWS)}", file=sys.stderr)
        return 2
    import torch

    from omp_bench.core import preflight
    from omp_bench.core.store import atomic_write_text

    no_cuda = None
    if o.device.startswith("cuda") and not torch.cuda.is_available():
        no_cuda = preflight.no_cuda_reason()
        print(f"gpu-check: no CUDA ({no_cuda}); running the CPU rows of the same checks at the {CPU_PROFILE} size "
              f"(CPU numbers, not GPU measurements)", flush=True)
        o = Options("cpu", CPU_PROFILE, 1, 3, 4, 32)
    rows = []
    for name in names:
        rows.append(run_row(name, o))
        r = rows[-1]
        print(f"{'[CPU] ' if no_cuda else ''}{r.name}: {verdict(r)}"
              f"{'' if r.met is None else f' (goal: {r.goal})'}: {r.value}", flush=True)
    atomic_write_text(a.out, report(rows, o, no_cuda))
    print(f"wrote {a.out}")
    failed = [r.name for r in rows if r.met is False]
    if failed:  # a lab's first contact, or its CI, should stop here: the report says why
        print(f"gpu-check: {len(failed)} of {len(rows)} rows not met: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
