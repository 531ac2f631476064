"""Where a sweep's runs execute, behind one small interface: a local process pool, Slurm (submitit), or Ray.

Every backend runs the same thing, `omp_bench.run.worker` on one run folder in a fresh process, so a run behaves the
same wherever it lands. The sweep drives an executor with

    submit(run_dirs)   queue the runs (an executor starts at most `workers` at once)
    poll()             advance, and return the runs that ended since the last call: [(run_dir, exit_code)]
    active()           the runs started and not yet ended
    stop()             end every started run (the workers record `stopped`) and drop the queue
    close()            release the backend

submitit and ray are optional: imported only when chosen, with a clear UserError when missing.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

from omp_bench.core.errors import UserError, unknown

NAMES = ("local", "slurm", "ray")
STOP_GRACE_S = 30.0  # a stopped worker gets this long to write its status before it is killed


class Executor:
    poll_interval = 1.0

    def submit(self, run_dirs: list[Path]) -> None:
        raise NotImplementedError

    def poll(self) -> list[tuple[Path, int | None]]:
        raise NotImplementedError

    def active(self) -> set[Path]:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


def worker_command(run_dir: Path, tensorboard: bool) -> list[str]:
    return [sys.executable, "-m", "omp_bench.run.worker", str(run_dir)] + (["--tensorboard"] if tensorboard else [])


def default_stop_signals() -> None:
    """In a worker, before exec: the default SIGINT disposition. A sweep launched in the background (nohup, a
    batch script, CI) inherits SIGINT ignored, and so would its workers: the sweep's own stop (SIGINT) would then
    wait out the grace period and kill them instead of letting them checkpoint and record `stopped`."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def worker_env(gpu: str | None) -> dict[str, str]:
    """A worker's environment: one CPU thread for torch/OpenMP, and (on a GPU machine) its own GPU for CUDA and
    for MuJoCo's EGL renderer."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.setdefault("MUJOCO_GL", "egl")
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpu
        if gpu.isdigit():
            env["MUJOCO_EGL_DEVICE_ID"] = gpu
    return env


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES entries (honouring a CUDA_VISIBLE_DEVICES we got)."""
    if "CUDA_VISIBLE_DEVICES" in os.environ:
        return [g.strip() for g in os.environ["CUDA_VISIBLE_DEVICES"].split(",") if g.strip() and g.strip() != "-1"]
    try:
        import torch
    except ImportError:
        return []
    return [str(i) for i in range(torch.cuda.device_count())]


# -- local ----------------------------------------------------------------------------------------------------
class LocalExecutor(Executor):
    """A pool of `workers` slots, each running one worker process at a time. With GPUs, slot i uses GPU
    i mod n_gpus (one slot per GPU by default). A worker's output goes to RUN_DIR/worker.log."""

    poll_interval = 0.5

    def __init__(self, workers: int | None = None, gpus: list[str] | None = None, tensorboard: bool = False,
                 command=None):
        if workers is not None and workers < 1:
            raise UserError(f"--workers must be at least 1, not {workers}")
        self.gpus = visible_gpus() if gpus is None else list(gpus)
        self.workers = workers or max(1, len(self.gpus))
        self.command = command or (lambda run_dir: worker_command(run_dir, tensorboard))  # run_dir -> argv
        self.queue: deque[Path] = deque()
        self.slots: dict[int, tuple[Path, subprocess.Popen]] = {}

    def submit(self, run_dirs: list[Path]) -> None:
        self.queue.extend(Path(d) for d in run_dirs)

    def _start(self, slot: int, run_dir: Path) -> None:
        gpu = self.gpus[slot % len(self.gpus)] if self.gpus else None
        with open(run_dir / "worker.log", "ab") as log:
            # a session of its own: a terminal's Ctrl-C reaches the sweep, which stops each worker exactly once
            proc = subprocess.Popen(self.command(run_dir), env=worker_env(gpu), stdout=log,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                    preexec_fn=default_stop_signals)
        self.slots[slot] = (run_dir, proc)

    def poll(self) -> list[tuple[Path, int | None]]:
        ended = []
        for slot, (run_dir, proc) in list(self.slots.items()):
            if proc.poll() is not None:
                ended.append((run_dir, proc.returncode))
                del self.slots[slot]
        for slot in range(self.workers):
            if slot not in self.slots and self.queue:
                self._start(slot, self.queue.popleft())
        return ended

    def active(self) -> set[Path]:
        return {run_dir for run_dir, _ in self.slots.values()}

    def pids(self) -> dict[Path, int]:
        return {run_dir: proc.pid for run_dir, proc in self.slots.values()}

    def stop(self) -> None:
        self.queue.clear()
        procs = [proc for _, proc in self.slots.values()]
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.time() + STOP_GRACE_S
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.slots.clear()


# -- Slurm (submitit) -----------------------------------------------------------------------------------------
class SubmititExecutor(Executor):
    """One Slurm job array (submitit) over the runs; `workers` caps how many run at once (array parallelism).

    A job that hits its time limit or is preempted is requeued by submitit and resumes from its checkpoint.
    cluster "local" runs the jobs as local processes through submitit (for trying it out without Slurm).
    """

    poll_interval = 10.0

    def __init__(self, folder: Path, workers: int | None = None, partition: str | None = None,
                 time_min: int = 24 * 60, gpus: int = 1, cpus: int = 2, mem_gb: int | None = None,
                 cluster: str | None = None, tensorboard: bool = False, name: str = "omp-bench"):
        submitit = _import("submitit", "slurm")
        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
        params = {"timeout_min": int(time_min), "gpus_per_node": int(gpus), "cpus_per_task": int(cpus),
                  "name": name, "slurm_array_parallelism": int(workers or 256)}
        if partition:
            params["slurm_partition"] = partition
        if mem_gb:
            params["mem_gb"] = int(mem_gb)
        self.executor.update_parameters(**params)
        if self.executor.cluster != "slurm":
            self.poll_interval = 0.5
        self.tensorboard = tensorboard
        self.jobs: dict[Path, object] = {}

    def submit(self, run_dirs: list[Path]) -> None:
        from omp_bench.sweep.slurm_job import RunJob

        run_dirs = [Path(d) for d in run_dirs]
        if not run_dirs:
            return
        jobs = self.executor.map_array(RunJob(), [str(d) for d in run_dirs], [self.tensorboard] * len(run_dirs))
        self.jobs.update(zip(run_dirs, jobs))

    @property
    def job_ids(self) -> list[str]:
        return [job.job_id for job in self.jobs.values()]

    def poll(self) -> list[tuple[Path, int | None]]:
        ended = []
        for run_dir, job in list(self.jobs.items()):
            if job.done():
                try:
                    code = job.result()
                except Exception:  # the job itself died (node failure, out of memory): the worker could not say
                    code = None
                ended.append((run_dir, code))
                del self.jobs[run_dir]
        return ended

    def active(self) -> set[Path]:
        return {d for d, job in self.jobs.items() if job.state in ("RUNNING", "COMPLETING")}

    def stop(self) -> None:
        for job in self.jobs.values():
            job.cancel(check=False)
        self.jobs.clear()


# -- Ray ------------------------------------------------------------------------------------------------------
def _ray_task(run_dir: str, tensorboard: bool) -> int:
    """Inside a Ray worker: run omp_bench.worker as a child process (Ray's workers are long-lived and shared, a
    run wants a fresh process), on the GPU Ray assigned; a cancelled task stops its child."""
    import ray

    gpu_ids = [str(g) for g in ray.get_gpu_ids()]
    env = worker_env(",".join(gpu_ids) if gpu_ids else None)
    with open(Path(run_dir) / "worker.log", "ab") as log:
        proc = subprocess.Popen(worker_command(Path(run_dir), tensorboard), env=env, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                preexec_fn=default_stop_signals)
    try:
        return proc.wait()
    except BaseException:  # ray.cancel raises KeyboardInterrupt here
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
        raise


class RayExecutor(Executor):
    """Ray tasks (one CPU and `gpus` GPUs each), on a cluster at `address` or on a local Ray started here.
    At most `workers` tasks are in flight at once."""

    poll_interval = 1.0

    def __init__(self, address: str | None = None, workers: int | None = None, gpus: float | None = None,
                 temp_dir: str | None = None, tensorboard: bool = False):
        ray = _import("ray", "ray")
        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = workers or os.cpu_count()
                if temp_dir:
                    kwargs["_temp_dir"] = str(temp_dir)
            ray.init(**kwargs)
        if gpus is None:
            gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.remote = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=0)(_ray_task)
        self.tensorboard = tensorboard
        self.queue: deque[Path] = deque()
        self.refs: dict[object, Path] = {}

    def submit(self, run_dirs: list[Path]) -> None:
        self.queue.extend(Path(d) for d in run_dirs)

    def poll(self) -> list[tuple[Path, int | None]]:
        ended = []
        if self.refs:
            ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=0)
            for ref in ready:
                run_dir = self.refs.pop(ref)
                try:
                    code = self.ray.get(ref)
                except Exception:  # the task died (its node, or a cancel)
                    code = None
                ended.append((run_dir, code))
        while self.queue and len(self.refs) < self.workers:
            run_dir = self.queue.popleft()
            self.refs[self.remote.remote(str(run_dir), self.tensorboard)] = run_dir
        return ended

    def active(self) -> set[Path]:
        return set(self.refs.values())

    def stop(self) -> None:
        self.queue.clear()
        for ref in list(self.refs):
            self.ray.cancel(ref)  # KeyboardInterrupt in the task: it stops its worker, which records `stopped`
        deadline = time.time() + STOP_GRACE_S
        pending = list(self.refs)
        while pending and time.time() < deadline:
            _, pending = self.ray.wait(pending, num_returns=len(pending), timeout=1.0)
        for ref in pending:
            self.ray.cancel(ref, force=True)
        self.refs.clear()

    def close(self) -> None:
        if self.started_here and self.ray.is_initialized():
            self.ray.shutdown()


# -- choosing one ---------------------------------------------------------------------------------------------
def _import(module: str, extra: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise UserError(f"--executor {extra} needs the {module} package: pip install 'omp-bench[{extra}]'") \
            from None


def make(name: str, *, workers: int | None = None, folder: Path | None = None, tensorboard: bool = False,
         partition: str | None = None, time_min: int | None = None, gpus: int | None = None,
         cluster: str | None = None, address: str | None = None, temp_dir: str | None = None) -> Executor:
    """The executor for a `--executor` name, with the options that apply to it."""
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be at least 1, not {workers}")
    if name == "local":
        return LocalExecutor(workers, tensorboard=tensorboard)
    if name == "slurm":
        if folder is None:
            raise ValueError("the slurm executor needs a folder for submitit's logs")
        return SubmititExecutor(folder, workers, partition=partition, time_min=time_min or 24 * 60,
                                gpus=1 if gpus is None else gpus, cluster=cluster, tensorboard=tensorboard)
    if name == "ray":
        return RayExecutor(address, workers, gpus, temp_dir=temp_dir, tensorboard=tensorboard)
    raise unknown("executor", name, NAMES)
