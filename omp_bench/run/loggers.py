"""Experiment trackers (`--logger tensorboard|wandb`), fed from the run's own records.

train.jsonl and eval.jsonl stay the source of truth: train_run hands each line it appends to the loggers (its
`on_event` callback), and each logger sends that same record on: every key of a train.jsonl line as
`train/<key>` (loss, its terms, grad_norm, lr, ...) at its step, an eval.jsonl line's numbers as `eval/<key>`
(success_rate, ...) at the evaluation's step with its rollout videos, and once per start of the run the resolved
config and the software stack (environment.json's content).

A run that resumes retrains the steps after its checkpoint, whose lines it drops from train.jsonl. A logger must
neither send those steps twice nor go back in steps (Weights & Biases drops a step lower than its last), so each
keeps in the run folder how far it got (logger-<name>.json: the last train step and evaluated epoch sent, and the
wandb run id) and sends only what lies beyond: a resumed run's retrained steps were sent by the attempt that was
stopped (resuming retrains them to the same values), and lines that attempt wrote without sending (killed in
between) are sent from the files when the run starts again. A logger added to a run already under way catches up
the same way. Weights & Biases runs offline (`RUN/wandb/offline-run-*`, no network, no login) unless WANDB_MODE
says otherwise, and each start continues the same run id: `wandb sync RUN/wandb/offline-run-*` uploads them.
"""
from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import secrets
import sys
from pathlib import Path
from typing import Iterator

from omp_bench.core import rundir, store
from omp_bench.core.errors import UserError, unknown
from omp_bench.run import video

NAMES = ("tensorboard", "wandb")
EXTRA = {"tensorboard": "tensorboard", "wandb": "wandb"}  # the package each needs, and its omp-bench extra
NOT_LOGGED = {"train": ("step",), "eval": ("step", "time")}  # the step is the x axis; a wall-clock stamp is not a curve


def check(names: list[str] | None) -> list[str]:
    """The --logger names, each once, in order; an unknown one or a missing package is a UserError (before
    anything is written)."""
    chosen = list(dict.fromkeys(names or []))
    for name in chosen:
        if name not in NAMES:
            raise unknown("logger", name, NAMES)
        if importlib.util.find_spec(EXTRA[name]) is None:
            raise UserError(f"--logger {name} needs the {EXTRA[name]} package: pip install 'omp-bench[{name}]'")
    return chosen


class Logger:
    """One tracker. train_run's events come in through __call__; a backend writes `_start`, `_scalars`,
    `_videos` and `_close`, and writes nothing into the run folder before `_start` (train_run may yet refuse the
    folder). `sent` is how far this tracker got, kept in RUN/logger-<name>.json."""

    name = ""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.state_file = rundir.logger_state_file(self.run_dir, self.name)
        self.sent = {"step": -1, "epoch": -1, **store.read_json_or_empty(self.state_file)}

    def __call__(self, kind: str, **kw) -> None:
        if kind == "start":  # at the step trained (a resumed run's checkpoint) or sent, whichever is later
            self._start(kw["config"], kw["environment"], max(kw["step"], self.sent["step"]))
            self.catch_up()
        elif kind in ("train", "eval"):
            self.send(kind, kw["record"])

    def catch_up(self) -> None:
        """Send the lines of train.jsonl and eval.jsonl beyond what was sent, in step order (an evaluation after
        the training lines of its step, as the run wrote them)."""
        lines = [(r["step"], 0, "train", r) for r in store.read_jsonl(rundir.train_log(self.run_dir))]
        lines += [(r["step"], 1, "eval", r) for r in store.read_jsonl(rundir.eval_log(self.run_dir))]
        for _, _, kind, record in sorted(lines, key=lambda line: line[:2]):
            self.send(kind, record)

    def send(self, kind: str, record: dict) -> None:
        position = "step" if kind == "train" else "epoch"  # an evaluation is known by its epoch, a line by its step
        if record[position] <= self.sent[position]:
            return  # sent by an earlier attempt of this run
        values = {f"{kind}/{k}": v for k, v in record.items() if k not in NOT_LOGGED[kind] and _is_number(v)}
        self._scalars(values, record["step"])
        if record.get("videos"):
            self._videos(record["videos"], record["step"])
        self.sent[position] = record[position]
        self._save()

    def _save(self) -> None:
        store.atomic_write_json(self.state_file, self.sent)

    def close(self) -> None:
        self._close()

    # -- what a backend writes --------------------------------------------------------------------------------
    def _start(self, config: dict, environment: dict, step: int) -> None:
        raise NotImplementedError

    def _scalars(self, values: dict[str, float], step: int) -> None:
        raise NotImplementedError

    def _videos(self, paths: list[str], step: int) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def video_tag(index: int) -> str:
    """The tag of an evaluation's index-th video: the same at every evaluation (whose seeds may all be new), so
    that the tracker shows one video per index with a step slider."""
    return f"eval/video{index}"


class TensorBoardLogger(Logger):
    """Scalars, the config and stack as text, and videos, in RUN/tensorboard (one event file per start)."""

    name = "tensorboard"

    def __init__(self, run_dir: Path):
        super().__init__(run_dir)
        self.writer = None

    def _start(self, config, environment, step):
        from torch.utils.tensorboard import SummaryWriter

        # made here, once train_run has claimed the folder: a writer makes its event file as it is made
        self.writer = SummaryWriter(log_dir=str(rundir.tensorboard_dir(self.run_dir)))
        for tag, value in (("config", config), ("environment", environment)):  # markdown: a code block reads as is
            self.writer.add_text(tag, "```\n" + json.dumps(value, indent=2) + "\n```", step)

    def _scalars(self, values, step):
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def _videos(self, paths, step):
        for i, path in enumerate(paths):  # the MP4s read back as (1, T, C, H, W)
            self.writer.add_video(video_tag(i), video_tensor(path), step, fps=video.FPS)
        self.writer.flush()

    def _close(self):
        if self.writer is not None:
            self.writer.close()


def video_tensor(path: str):
    """An MP4 -> the (1, T, C, H, W) uint8 tensor SummaryWriter.add_video takes."""
    import imageio.v3 as iio
    import torch

    return torch.from_numpy(iio.imread(path)).permute(0, 3, 1, 2)[None]


def wandb_mode() -> str:
    """offline unless the user set WANDB_MODE (online, say, after `wandb login`): a benchmark run never needs
    the network, and a cluster node often has none."""
    return os.environ.get("WANDB_MODE") or "offline"


class WandbLogger(Logger):
    """A Weights & Biases run in RUN/wandb, its id kept in logger-wandb.json so that every start of the run
    continues it. Project: $WANDB_PROJECT or omp-bench; name: the run's method/task/seed."""

    name = "wandb"

    def __init__(self, run_dir: Path):
        super().__init__(run_dir)
        import wandb

        self.wandb = wandb
        self.run = None

    def _start(self, config, environment, step):
        wandb, mode = self.wandb, wandb_mode()
        if "id" not in self.sent:  # the run's first start with this logger
            self.sent["id"] = secrets.token_hex(4)  # 8 characters, like wandb's own ids
            self._save()
        self.run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", "omp-bench"), id=self.sent["id"], resume="allow",
            name=f"{config['method']}/{config['task']}/seed{config['seed']}", dir=str(self.run_dir), mode=mode,
            config={**config, "environment": environment},
            # no console capture (the run's own log has it) and no system-metrics sampler (its CPU is the run's)
            settings=wandb.Settings(console="off", x_disable_stats=True, silent=True))
        if mode == "offline":
            print(f"wandb: offline run {self.sent['id']} in {Path(self.run.dir).parent}; upload with "
                  f"`wandb sync {rundir.wandb_dir(self.run_dir)}/offline-run-*`", file=sys.stderr, flush=True)

    def _scalars(self, values, step):
        self.run.log(values, step=step)

    def _videos(self, paths, step):
        self.run.log({video_tag(i): self.wandb.Video(p, caption=Path(p).stem, format="mp4")
                      for i, p in enumerate(paths)}, step=step)

    def _close(self):
        if self.run is not None:
            self.run.finish()


BACKENDS = {"tensorboard": TensorBoardLogger, "wandb": WandbLogger}


class Loggers:
    """Several loggers as one on_event callback."""

    def __init__(self, loggers: list[Logger]):
        self.loggers = loggers

    def __call__(self, kind: str, **kw) -> None:
        for logger in self.loggers:
            logger(kind, **kw)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


@contextlib.contextmanager
def opened(names: list[str] | None, run_dir: Path) -> Iterator[Loggers | None]:
    """The loggers named for a run (None without any), closed when the block ends, however it ends."""
    names = check(names)
    if not names:
        yield None
        return
    loggers = Loggers([])
    try:
        for name in names:
            loggers.loggers.append(BACKENDS[name](run_dir))
        yield loggers
    finally:
        loggers.close()
