"""One benchmark run: demos -> training with EMA -> periodic evaluation of the EMA model -> checkpoints and logs.

Reads top to bottom. Evaluation "at epoch e" happens after e completed epochs, for e = 0, eval_every, ..., epochs.
The latest checkpoint is written right after each evaluation line, and records the last evaluated epoch, so a
restarted run drops any evaluation line written after that checkpoint and continues without repeating or losing
an evaluation. A run with eval.enabled false (a dataset without a simulator) evaluates never: it checkpoints every
checkpoint_every epochs and at its last, keeping the EMA policies of its latest keep_top_k checkpoints.
"""
from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from omp_bench.core import allocator, cores, precision, preflight
from omp_bench.core import stack as envinfo
from omp_bench.core import rundir, store
from omp_bench.core.config import RunConfig
from omp_bench.data.demos import dataset_for_run
from omp_bench.data.replay import SequenceDataset
from omp_bench.envs import egl_device
from omp_bench.methods import registry as methods
from omp_bench.core.errors import UserError
from omp_bench.run import keep, stopping, topk
from omp_bench.run.evaluate import Evaluator, evaluation_seeds
from omp_bench.run.step import NonFiniteStep, optimisation, schedule_steps, train_step, use_optimizer_kernel
from omp_bench.model.conv import resolve_conv_impl
from omp_bench.model.policy import build_policy


def prepare_run_dir(cfg: RunConfig, run_dir: Path) -> None:
    """Write config.yaml, or check that an existing run folder holds the same config (refuse otherwise)."""
    rundir.claim(run_dir, cfg.config_hash(), cfg.to_dict())


def load_checkpoint(path: Path) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UserError(f"corrupt checkpoint {path}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}") \
            from None


def save_checkpoint(path: Path, policy, ema, optimizer, scheduler, gen, epoch: int, step: int, last_eval: int,
                    best: float) -> None:
    """latest.pt: everything a resumed run needs to continue as if never stopped, the RNG streams included (the
    CUDA ones where the run trains on CUDA: its noise and (t, r) draws are made there)."""
    rng = {"torch_rng": torch.get_rng_state()}
    if policy.device.type == "cuda":
        rng["cuda_rng"] = torch.cuda.get_rng_state_all()
    store.atomic_torch_save({
        "policy": policy.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(), "sampler_rng": gen.get_state(), **rng,
        "epoch": epoch, "step": step, "last_eval": last_eval, "best_success": best}, path)


def restore(ck: dict, policy, ema, optimizer, scheduler, gen, optimizer_impl: str) -> None:
    """Load latest.pt's training state (read to the CPU) into a run built on its own device: afterwards every tensor
    the next step touches (weights, normaliser buffers, EMA shadow, optimiser moments and step counts) sits on its
    parameter's device and dtype. A checkpoint from before the CUDA RNG was saved loads too (that stream restarts)."""
    policy.load_state_dict(ck["policy"])  # copies into the policy's own tensors, on its device
    ema.load_state_dict(ck["ema"])
    optimizer.load_state_dict(ck["optimizer"])  # casts the moments to each parameter's device and dtype
    use_optimizer_kernel(optimizer, optimizer_impl)
    place_step_counts(optimizer)
    scheduler.load_state_dict(ck["scheduler"])
    gen.set_state(ck["sampler_rng"])
    torch.set_rng_state(ck["torch_rng"])
    if "cuda_rng" in ck and torch.cuda.is_available():
        for index, state in enumerate(ck["cuda_rng"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(state, index)


def tensors_the_next_step_touches(policy, ema, optimizer):
    """(name, tensor, the tensor whose device and dtype it must have) for what a resumed step reads: weights and
    buffers, EMA shadow and evaluated copy, optimiser state (a step count only for the fused kernel, which reads it
    on the device; the others keep it on the CPU)."""
    params = list(policy.parameters())
    yield from ((f"policy {n}", t, t) for n, t in [*policy.named_parameters(), *policy.named_buffers()])
    yield from ((f"ema shadow {i}", s, p) for i, (s, p) in enumerate(zip(ema.state_dict()["shadow_params"], params)))
    yield from ((f"ema model {n}", t, t) for n, t in [*ema.model.named_parameters(), *ema.model.named_buffers()])
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            for key, value in optimizer.state[p].items():
                if key != "step" or group["fused"]:
                    yield f"optimizer {key} {i}", value, p


def place_step_counts(optimizer) -> None:
    """Adam's step counts where the kernel now chosen reads them: on the parameter's device for the fused and
    capturable kernels, on the CPU otherwise (as torch makes them). optimizer.load_state_dict placed them for the
    kernel the checkpoint was written with, which train.optimizer_impl (not hashed) may have changed since."""
    for group in optimizer.param_groups:
        on_device = group.get("fused") or group.get("capturable")
        for p in group["params"]:
            state = optimizer.state.get(p, {})
            if isinstance(state.get("step"), torch.Tensor):
                state["step"] = state["step"].to(p.device if on_device else "cpu", torch.float32)


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def train_run(cfg: RunConfig, run_dir: Path, show_progress: bool = True, on_event=None) -> dict:
    """Train one run to completion (resuming if its folder has a checkpoint). Returns the final status; a run
    that raises is recorded as `failed` with its error (a non-finite step: its step and loss terms) before the
    exception goes on, and its last good checkpoint stays as it was; one stopped by a signal (run.stopping) is
    recorded as `stopped`."""
    run_dir = Path(run_dir)
    device = preflight.run_inputs(cfg, run_dir)
    prepare_run_dir(cfg, run_dir)
    if keep.is_finished(run_dir):  # finished before (its latest.pt holds no training state): nothing to train
        rundir.write_status(run_dir, state="done", error=None)
        return rundir.read_status(run_dir)
    try:
        with stopping.recorded(run_dir):
            return _train(cfg, run_dir, device, show_progress, on_event)
    except Exception as exc:
        error = failure_message(exc, run_dir)
        rundir.record_outcome(run_dir, state="failed", error=error, finished=time.time())
        if isinstance(exc, (NonFiniteStep, store.DiskFull)):  # the command's one line says what is kept too
            raise type(exc)(error.removeprefix(f"{type(exc).__name__}: ")) from exc
        raise


def failure_message(exc: BaseException, run_dir: Path) -> str:
    """`NonFiniteStep: non-finite loss at step 12: loss=nan ...; the last good checkpoint (epoch 1) is kept ...`"""
    message = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
    saved = rundir.read_status(run_dir).get("checkpoint_epoch")
    if isinstance(exc, NonFiniteStep):
        message += (f"; the last good checkpoint (epoch {saved}) is kept in {rundir.CHECKPOINTS}/"
                    f"{rundir.CHECKPOINT_FILES['last']}" if saved is not None else "; no checkpoint had been saved")
    if isinstance(exc, store.DiskFull):
        message += (f"; once there is space the same command resumes from epoch {saved}" if saved is not None
                    else "; once there is space the same command starts the run afresh")
    return message


def _train(cfg: RunConfig, run_dir: Path, device: str, show_progress: bool, on_event) -> dict:
    cores.use(cfg.train.threads)  # the cores this run is given (core/cores.py); environment.json records it
    host_memory = allocator.retain_freed_memory()  # each step's freed tensors kept for the next (core/allocator.py)
    precision.apply_tf32(cfg.train.tf32)  # before anything runs on the device; recorded in environment.json
    rendering = egl_device.choose(device)  # before MuJoCo opens its first EGL display (demos, evaluation)
    environment = envinfo.stack(device, autocast="bf16" if cfg.train.amp else None, requested=cfg.train.device,
                                dde_precision=cfg.objective.get("dde_precision")
                                if cfg.objective.get("derivative") == "dde" else None,
                                conv_impl=resolve_conv_impl(cfg.network.conv_impl, device), task=cfg.task)
    environment = {**environment, "rendering": rendering, "host_allocator": host_memory,
                   "method": methods.get(cfg.method).provenance()}
    store.atomic_write_json(rundir.environment_file(run_dir), environment)
    if "device_choice" in environment:  # train.device auto: say where it trains, a silent CPU run costs days
        print(f"train.device {environment['device_choice']}", file=sys.stderr, flush=True)
    rundir.write_status(run_dir, state="running", config_hash=cfg.config_hash(), error=None,
                        evaluated=cfg.eval.enabled)  # false: tables and status say "not evaluated", never 0%
    say = on_event or (lambda **kw: None)

    data_path = dataset_for_run(cfg)
    ds = SequenceDataset(data_path, cfg.horizon.horizon, cfg.horizon.n_obs_steps, cfg.horizon.n_action_steps,
                         points=cfg.train.train_points, holdout_validation=cfg.data.holdout_validation,
                         channels=cfg.network.pc_channels)
    gen = seed_everything(cfg.seed)
    policy = build_policy(cfg, ds.action_dim, ds.state_dim, device)
    policy.fit_normalizers(ds.action, ds.state, ds.point_cloud)
    rundir.write_status(run_dir, nfe=policy.nfe)  # so reading results never builds an objective (torch)
    ds.to_device(device)  # batches are gathered where they are trained on: no per-step host gather and copy
    if cfg.train.compile:
        policy.compile_unet()
    # steps an epoch, counted by the sampler that yields them: the schedule spans exactly the steps trained
    steps_per_epoch = cfg.train.steps_per_epoch or ds.batches_per_epoch(cfg.train.batch_size, cfg.train.drop_last)
    epochs = cfg.epochs
    optimizer, scheduler, ema = optimisation(cfg, policy, schedule_steps(cfg, steps_per_epoch))

    latest = rundir.checkpoint_file(run_dir, "last")
    eval_log, train_log = rundir.eval_log(run_dir), rundir.train_log(run_dir)
    epoch, step, last_eval, best = 0, 0, -1, -1.0
    saved = None  # the epoch of the latest checkpoint
    if latest.exists():
        ck = load_checkpoint(latest)
        restore(ck, policy, ema, optimizer, scheduler, gen, cfg.train.optimizer_impl)
        epoch, step, last_eval, best = ck["epoch"], ck["step"], ck["last_eval"], ck["best_success"]
        saved = epoch
        # evaluation and training lines written after this checkpoint would be repeated: drop them, so that the
        # logs of a resumed run are those of the uninterrupted run
        kept = [r for r in store.read_jsonl(eval_log) if r["epoch"] <= last_eval]
        store.rewrite_jsonl(eval_log, kept)
        logged = store.read_jsonl(train_log)
        if any(r["step"] > step for r in logged):
            store.rewrite_jsonl(train_log, [r for r in logged if r["step"] <= step])
        say(kind="resume", epoch=epoch)
    else:  # an attempt killed before its first checkpoint may have logged: start its logs afresh too
        for log in (eval_log, train_log):
            log.unlink(missing_ok=True)
    say(kind="start", config=cfg.to_dict(), environment=environment, step=step)  # the loggers (run/loggers.py)

    evaluates = cfg.eval.enabled  # false: a dataset without a simulator (docs/data.md)
    evaluator = Evaluator(cfg, device) if evaluates else None
    ckpt_every = cfg.train.checkpoint_every or cfg.train.eval_every
    progress = _progress(show_progress, epochs, epoch, cfg, evaluates)
    last_success = None
    try:
        while True:
            if evaluates and (epoch % cfg.train.eval_every == 0 or epoch == epochs) and epoch > last_eval:
                ema_policy = ema.sync(policy)
                seeds, seed_protocol = evaluation_seeds(cfg, epoch)
                rec = {"epoch": epoch, "step": step, "time": round(time.time(), 1), "seed_protocol": seed_protocol,
                       **evaluator.evaluate(ema_policy, seeds, cfg.eval.video_episodes,
                                            lambda s, e=epoch: rundir.eval_video_file(run_dir, e, s),
                                            f"{cfg.method} epoch {epoch}")}
                with stopping.held():  # a stop now waits for the evaluation's line and checkpoints
                    store.append_jsonl(eval_log, rec)
                    kept = keep.kept_state(ema_policy, cfg.train.kept_precision)
                    topk.offer(run_dir, cfg.train.keep_top_k, epoch, rec["success_rate"], kept)
                    last_eval, last_success = epoch, rec["success_rate"]
                    if rec["success_rate"] >= best:  # ties: the later epoch, as the top-k ranks them
                        best = rec["success_rate"]
                        keep.keep_best(run_dir, epoch, best, kept)
                    save_checkpoint(latest, policy, ema, optimizer, scheduler, gen, epoch, step,
                                    last_eval, best)
                    saved = epoch
                say(kind="eval", epoch=epoch, success=rec["success_rate"], videos=rec.get("videos", []), record=rec)
                progress.evaluated(epoch, rec)
            elif (epoch % ckpt_every == 0 or (epoch == epochs and not evaluates)) and 0 < epoch != saved:
                with stopping.held():
                    if not evaluates:  # no score to rank by: the top k are the latest k (docs/protocol.md)
                        topk.offer(run_dir, cfg.train.keep_top_k, epoch, None,
                                   keep.kept_state(ema.sync(policy), cfg.train.kept_precision))
                    save_checkpoint(latest, policy, ema, optimizer, scheduler, gen, epoch, step,
                                    last_eval, best)
                    saved = epoch
            rundir.write_status(run_dir, epoch=epoch, epochs=epochs, last_success=last_success, best_success=best,
                                checkpoint_epoch=saved)
            if epoch >= epochs:
                break
            t0 = t_log = time.time()  # evaluation time is not counted in a step
            steps_since_log = 0
            for batch in ds.epoch(cfg.train.batch_size, gen, cfg.train.steps_per_epoch,
                                  drop_last=cfg.train.drop_last):
                batch = _to(batch, device)
                metrics = train_step(policy, batch, optimizer, scheduler, ema, cfg.train.grad_clip, step,
                                     amp=cfg.train.amp)
                step += 1
                steps_since_log += 1
                if step % cfg.train.log_every == 0:
                    now = time.time()
                    line = {"step": step, "epoch": epoch, "lr": scheduler.get_last_lr()[0], **metrics,
                            "seconds_per_step": round((now - t_log) / steps_since_log, 4)}  # wall time
                    store.append_jsonl(train_log, line)
                    say(kind="train", record=line)
                    t_log, steps_since_log = now, 0
            epoch += 1
            progress.advance(metrics.get("loss"), last_success, (time.time() - t0) / steps_per_epoch)
            say(kind="epoch", epoch=epoch, loss=metrics.get("loss"))
    finally:
        progress.close()
        if evaluator is not None:
            evaluator.close()
    keep.finish(run_dir, ema.sync(policy), cfg, {"epoch": epoch, "step": step, "last_eval": last_eval,
                                                 "best_success": best})
    rundir.write_status(run_dir, state="done", epoch=epoch, epochs=epochs, best_success=best)
    return rundir.read_status(run_dir)


def _to(batch: dict, device) -> dict:
    return {k: _to(v, device) if isinstance(v, dict) else v.to(device, non_blocking=True) for k, v in batch.items()}


class _progress:
    """Training progress: a rich bar with the loss and the last success rate on a terminal; in a log file (a sweep
    worker, a Slurm job, CI) a plain line per evaluation and every few epochs instead, since a bar redrawn in a
    file reads as nothing until the end. Silent when disabled."""

    LINES = 10  # about this many epoch lines per run in a log, besides one per evaluation

    def __init__(self, enabled: bool, epochs: int, start: int, cfg, evaluates: bool = True):
        import sys

        self.bar = None
        self.lines = enabled and not sys.stdout.isatty()
        self.name = f"{cfg.method} {cfg.task} seed {cfg.seed}"
        self.unscored = "-" if evaluates else "not evaluated"
        self.epochs, self.epoch = epochs, start
        self.every = max(1, epochs // self.LINES)
        if not enabled or self.lines:
            if self.lines:
                self._say(f"{'resuming at' if start else 'starting'} epoch {start}/{epochs}")
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn(f"[bold]{cfg.method}[/] {cfg.task} seed {cfg.seed}"), BarColumn(),
                            MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeRemainingColumn())
        self.bar.start()
        self.task = self.bar.add_task("train", total=epochs, completed=start, info="")

    def _say(self, text: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {self.name}: {text}", flush=True)

    def advance(self, loss, success, step_s):
        self.epoch += 1
        if self.bar:
            s = self.unscored if success is None else f"{success:.0%}"
            self.bar.update(self.task, advance=1, info=f"loss {loss:.4f} | success {s} | {step_s:.2f}s/step")
        elif self.lines and (self.epoch % self.every == 0 or self.epoch == self.epochs):
            self._say(f"epoch {self.epoch}/{self.epochs} loss {loss:.4f} {step_s:.2f}s/step")

    def evaluated(self, epoch: int, rec: dict) -> None:
        if self.lines:
            self._say(f"eval at epoch {epoch}/{self.epochs}: success {rec['success_rate']:.0%} over "
                      f"{rec['episodes']} episodes ({rec['eval_seconds']:.0f} s)")

    def close(self):
        if self.bar:
            self.bar.stop()
