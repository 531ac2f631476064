"""Where a sweep's runs execute, behind one small interface: a local process pool, Slurm (submitit), or Ray.

Every backend runs the same thing, `omp_bench.run.worker` on one run folder in a fresh process, so a run behaves the
same wherever it lands. The launcher (omp_bench.sweep.launcher) drives an executor with

    submit(run_dirs)   start these runs now; returns one handle per run (omp_bench.sweep.handles.RunHandle)
    max_in_flight      how many runs the launcher keeps submitted at once (`workers`); None: all at once, for a
                       backend that throttles them itself (a Slurm job array's %N parallelism)
    poll_interval      seconds between the launcher's looks at the handles
    close()            release the backend

and everything else (waiting, stopping, reading exit codes) goes through the handles.
submitit and ray are optional: imported only when chosen, with a clear UserError when missing.
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import subprocess
import time
from pathlib import Path

from omp_bench.core import cores, preflight, rundir
from omp_bench.core.errors import UserError, unknown
from omp_bench.core.imports import own_module_command
from omp_bench.sweep.handles import STOP_GRACE_S, ProcessHandle, RayHandle, RunHandle, SubmititHandle

NAMES = ("local", "slurm", "ray")


class Executor:
    poll_interval = 1.0
    workers = 1

    def submit(self, run_dirs: list[Path]) -> list[RunHandle]:
        raise NotImplementedError

    @property
    def max_in_flight(self) -> int | None:
        return self.workers

    def close(self) -> None:
        pass


def worker_command(run_dir: Path, loggers: tuple[str, ...] = ()) -> list[str]:
    return [*own_module_command("omp_bench.run.worker"), str(run_dir),
            *(arg for name in loggers for arg in ("--logger", name))]


def default_stop_signals() -> None:
    """In a worker, before exec: the default SIGINT disposition. A sweep launched in the background (nohup, a
    batch script, CI) inherits SIGINT ignored, and so would its workers: the sweep's own stop (SIGINT) would then
    wait out the grace period and kill them instead of letting them checkpoint and record `stopped`."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def worker_env(gpu: str | None, cores_given: int) -> dict[str, str]:
    """A worker's environment: the cores its run is given ($OMP_BENCH_CORES, which its training threads follow,
    core/cores.py), one OpenMP/MKL thread for everything else it starts (its evaluation environment workers share
    those cores), and (on a GPU machine) its own GPU. The worker finds the EGL device that is that GPU itself
    (envs.egl_device): an EGL index is no CUDA index."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env[cores.CORES_ENV] = str(cores_given)
    env.setdefault("MUJOCO_GL", "egl")
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpu
    return env


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES entries (honouring a CUDA_VISIBLE_DEVICES we got)."""
    given = preflight.gpus_given()
    if given is not None:
        return given
    try:
        import torch
    except ImportError:
        return []
    return [str(i) for i in range(torch.cuda.device_count())]


# -- local ----------------------------------------------------------------------------------------------------
class LocalExecutor(Executor):
    """Worker processes on this machine, `workers` at once (the launcher keeps to that). With GPUs each run gets
    the GPU that the fewest of this sweep's live runs use (one run per GPU by default; more workers than GPUs
    share them evenly). A worker's output goes to RUN_DIR/worker.log."""

    poll_interval = 0.5

    def __init__(self, workers: int | None = None, gpus: list[str] | None = None, loggers: tuple[str, ...] = (),
                 command=None):
        if workers is not None and workers < 1:
            raise UserError(f"--workers must be at least 1, not {workers}")
        self.gpus = visible_gpus() if gpus is None else list(gpus)
        self.workers = workers or max(1, len(self.gpus))
        self.command = command or (lambda run_dir: worker_command(run_dir, loggers))  # run_dir -> argv
        self.live: list[ProcessHandle] = []  # what this executor started and has not seen end, for the GPUs

    def submit(self, run_dirs: list[Path]) -> list[ProcessHandle]:
        return [self._start(Path(d)) for d in run_dirs]

    def _start(self, run_dir: Path) -> ProcessHandle:
        gpu = self._least_used_gpu()
        with open(run_dir / "worker.log", "ab") as log:
            # a session of its own: a terminal's Ctrl-C reaches the sweep, which stops each worker exactly once
            env = worker_env(gpu, cores.share(self.workers))  # this machine's cores among the runs in flight
            proc = subprocess.Popen(self.command(run_dir), env=env, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True,
                                    preexec_fn=default_stop_signals)
        handle = ProcessHandle(run_dir, proc, gpu)
        self.live.append(handle)
        return handle

    def _least_used_gpu(self) -> str | None:
        if not self.gpus:
            return None
        self.live = [h for h in self.live if not h.done()]
        in_use = [h.gpu for h in self.live]
        return min(self.gpus, key=in_use.count)  # ties: the first, so the runs fill the GPUs in order


# -- Slurm (submitit) -----------------------------------------------------------------------------------------


def slurm_signal_delay_s(time_min: int) -> int:
    """Seconds before the time limit at which submitit's USR2 asks the job to checkpoint and requeue itself.
    Slurm checks limits every 30 s and sends the signal at the first check within delay + 30 s of the end, so a
    delay near the limit would signal a job as it starts; short test limits (2 min) get 30 s, long ones 90 s."""
    return int(max(30, min(90, time_min * 60 // 4)))


def parse_slurm_options(options: list[str] | None) -> dict[str, str]:
    """--slurm-option account=lab --slurm-option qos=high -> {"account": "lab", "qos": "high"}: any sbatch
    option (without its dashes), passed through unchanged, so a cluster's own options need no code change."""
    out: dict[str, str] = {}
    for item in options or []:
        key, sep, value = item.partition("=")
        key = key.strip().lstrip("-")
        if not sep or not key or not value.strip():
            raise UserError(f"--slurm-option {item!r} is not KEY=VALUE (an sbatch option without its dashes, "
                            f"e.g. account=mylab, qos=high, constraint=a100)")
        out[key.replace("-", "_")] = value.strip()
    return out


def require_slurm_client() -> None:
    import shutil

    missing = [tool for tool in ("sbatch", "squeue", "scontrol") if shutil.which(tool) is None]
    if missing:
        raise UserError(f"--executor slurm needs the Slurm client ({', '.join(missing)} not on PATH); run on a "
                        f"login node, or use --cluster local to try the Slurm path without Slurm")


def slurm_partitions() -> tuple[dict[str, set[str]], str | None] | None:
    """partition -> the generic resources its nodes offer (sinfo's %G: "gpu:a100:4(S:0-1)", "(null)"), and the
    default partition (sinfo marks it with a *); None when the cluster cannot be asked (no sinfo, no controller)."""
    import shutil

    if shutil.which("sinfo") is None:
        return None
    try:
        proc = subprocess.run(["sinfo", "-h", "-o", "%P|%G"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    if proc.returncode != 0:
        return None
    gres: dict[str, set[str]] = {}
    default = None
    for line in proc.stdout.splitlines():
        name, sep, offered = line.strip().partition("|")
        if not sep or not name:
            continue
        if name.endswith("*"):
            name = default = name[:-1]
        gres.setdefault(name, set()).add(offered.strip())
    return (gres, default) if gres else None


def offers_gpus(gres: str) -> bool:
    """Whether one of sinfo's gres lists ("gpu:a100:4(S:0-1),mps:100", "(null)") holds GPUs."""
    return re.search(r"(^|,)gpu(:|\(|,|$)", gres) is not None


def require_gpus_offered(gpus: int, partition: str | None, defaulted: bool = False) -> None:
    """A GPU request that the partition it goes to cannot meet, refused before anything is written or submitted
    (sbatch would refuse the whole array with "Invalid generic resource (gres) specification"). Only where the
    cluster can be asked and knows the partition: otherwise sbatch's own answer stands."""
    if gpus < 1:
        return
    asked = slurm_partitions()
    if asked is None:
        return
    gres, default = asked
    targets = partition.split(",") if partition else [default] if default else list(gres)
    if not all(t in gres for t in targets):
        return  # a partition Slurm does not know: sbatch's error names it
    if any(offers_gpus(g) for t in targets for g in gres[t]):
        return
    elsewhere = sorted(p for p, offered in gres.items() if p not in targets and any(map(offers_gpus, offered)))
    where = (f"partition {partition}" if partition else f"partition {default} (the default)" if default
             else "no partition")
    offered = ", ".join(sorted({g for t in targets for g in gres[t]}))
    raise UserError(f"--gpus {gpus}{' (the default)' if defaulted else ''}: {where} offers no GPUs (sinfo -o %G: "
                    f"{offered}); --gpus 0 for CPU nodes"
                    + (f", or --partition {' / '.join(elsewhere)} for GPU nodes" if elsewhere else ""))


class SubmititExecutor(Executor):
    """One Slurm job array (submitit) over the runs; `workers` caps how many run at once (array parallelism).

    A job that hits its time limit or is preempted is requeued by submitit and resumes from its checkpoint.
    Each run folder gets a scheduler.json with its job id and log paths, which `omp-bench status` reads.
    cluster "local" runs the jobs as local processes through submitit (for trying it out without Slurm).
    """

    poll_interval = 5.0
    prepares_datasets = True  # the jobs only read the demos the sweep made before submitting
    max_in_flight = None  # all the runs in one job array: its %N parallelism (`workers`) throttles them on Slurm

    def __init__(self, folder: Path, workers: int | None = None, partition: str | None = None,
                 time_min: int = 24 * 60, gpus: int | None = None, cpus: int = 2, mem_gb: int | None = None,
                 cluster: str | None = None, loggers: tuple[str, ...] = (), name: str = "omp-bench",
                 options: dict[str, str] | None = None, max_requeues: int = 20):
        submitit = _import("submitit", "slurm")
        if cluster in (None, "slurm"):
            require_slurm_client()  # else submitit would quietly fall back to running everything locally
            cluster = "slurm"
            require_gpus_offered(1 if gpus is None else gpus, partition or (options or {}).get("partition"),
                                 defaulted=gpus is None)
        gpus = 1 if gpus is None else gpus  # a run trains on one GPU unless told it has none
        # each time limit costs one requeue: allow many, a long run in a short partition needs them
        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster,
                                              slurm_max_num_timeout=int(max_requeues))
        params = {"timeout_min": int(time_min), "gpus_per_node": int(gpus), "cpus_per_task": int(cpus),
                  "name": name, "stderr_to_stdout": True,  # one log per job: progress lines and errors together
                  "slurm_array_parallelism": int(workers or 256),
                  "slurm_signal_delay_s": slurm_signal_delay_s(time_min)}
        if partition:
            params["slurm_partition"] = partition
        if mem_gb:
            params["mem_gb"] = int(mem_gb)
        if options:
            params["slurm_additional_parameters"] = dict(options)
        self.executor.update_parameters(**params)  # the slurm_ ones apply on Slurm only
        if self.executor.cluster != "slurm":
            self.poll_interval = 0.5
        self.loggers = tuple(loggers)
        # asked by every handle whose job has a result: one squeue per poll, not one per job
        self.queue = SlurmQueueView(max_age_s=1.0) if self.executor.cluster == "slurm" else None

    def submit(self, run_dirs: list[Path]) -> list[SubmititHandle]:
        from omp_bench.sweep.slurm_job import RunJob

        run_dirs = [Path(d) for d in run_dirs]
        if not run_dirs:
            return []
        try:
            # submitit prints a refusing sbatch's stderr as well as raising it: the one line below says it
            with contextlib.redirect_stderr(io.StringIO()):
                jobs = self.executor.map_array(RunJob(), [str(d) for d in run_dirs],
                                               [self.loggers] * len(run_dirs))
        except Exception as exc:  # sbatch refused (no reachable controller, a bad partition or option)
            lines = [ln for ln in str(exc).splitlines() if ln.strip()]
            reason = next((ln for ln in reversed(lines) if "error" in ln.lower() or "fatal" in ln.lower()),
                          lines[-1] if lines else type(exc).__name__)
            raise UserError(f"sbatch refused the job array of {len(run_dirs)} runs: {reason.strip()[:300]} "
                            f"(log: {self.executor.folder})") from None
        for run_dir, job in zip(run_dirs, jobs):
            rundir.write_scheduler(run_dir, executor="slurm", job_id=job.job_id, submitted=time.time(),
                                   stdout=str(job.paths.stdout.resolve()))
        if self.queue is not None:
            self.queue.track(job.job_id for job in jobs)
        still_queued = self.queue.holds if self.queue is not None else None
        return [SubmititHandle(d, job, still_queued) for d, job in zip(run_dirs, jobs)]


class SlurmQueueView:
    """Slurm's queue as far as this sweep's job arrays go, read again once it is older than `max_age_s`: every
    handle asks it in the same poll, and a login node's squeue is shared by everyone on it."""

    def __init__(self, max_age_s: float):
        self.max_age_s = max_age_s
        self.job_ids: list[str] = []
        self.queue: dict[str, tuple[str, str]] = {}
        self.read_at = float("-inf")

    def track(self, job_ids) -> None:
        self.job_ids.extend(job_ids)
        self.read_at = float("-inf")  # new arrays: the last reading does not cover them

    def holds(self, job_id: str) -> bool:
        if time.time() - self.read_at > self.max_age_s:
            self.queue = slurm_queue(self.job_ids)
            self.read_at = time.time()
        return _still_queued(job_id, self.queue)


def _still_queued(job_id: str, queue: dict) -> bool:
    # a one-task array that was requeued may be listed by its array id alone
    return job_id in queue or job_id.split("_")[0] in queue


def slurm_queue(job_ids: list[str]) -> dict[str, tuple[str, str]]:
    """job id -> (state, reason) of the jobs still in Slurm's queue ({} without a Slurm client or jobs)."""
    import shutil

    if not job_ids or shutil.which("squeue") is None:
        return {}
    arrays = sorted({j.split("_")[0] for j in job_ids})
    try:
        out = subprocess.run(["squeue", "-h", "-r", "-o", "%i|%T|%r", "-j", ",".join(arrays)], capture_output=True,
                             text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    queue = {}
    for line in out.splitlines():
        parts = line.strip().split("|")
        if len(parts) == 3:
            queue[parts[0]] = (parts[1], "" if parts[2] in ("None", "(null)") else parts[2])
    return queue


# -- Ray ------------------------------------------------------------------------------------------------------
def _ray_task(run_dir: str, loggers: tuple[str, ...], cores_given: int) -> int:
    """Inside a Ray worker: run omp_bench.worker as a child process (Ray's workers are long-lived and shared, a
    run wants a fresh process), on the GPU Ray assigned; a cancelled task stops its child."""
    import ray

    gpu_ids = [str(g) for g in ray.get_gpu_ids()]
    env = worker_env(",".join(gpu_ids) if gpu_ids else None, cores_given)
    env["OMP_BENCH_DEMOS_READ_ONLY"] = "1"  # the sweep made the demos before it submitted (data.demos)
    with open(Path(run_dir) / "worker.log", "ab") as log:
        proc = subprocess.Popen(worker_command(Path(run_dir), loggers), env=env, stdout=log,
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


def _check_reachable(address: str) -> None:
    """A HOST:PORT with nothing listening is a one-line error now; ray.init would retry for minutes."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return  # "auto", ray://..., and other forms are Ray's to resolve
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise UserError(f"--ray-address {address}: no Ray cluster reachable there ({exc.strerror or exc}); "
                        f"start one with `ray start --head --port {port}` or give its HOST:PORT") from None


RUN_ENV = ("OMP_BENCH_CACHE", "MUJOCO_GL", "PYTHONPATH")  # the environment a run on a Ray cluster needs from us


class RayExecutor(Executor):
    """Ray tasks (one CPU and `gpus` GPUs each), on a cluster at `address` or on a local Ray started here.
    The launcher keeps at most `workers` tasks in flight (default: as many as the cluster's CPUs hold)."""

    poll_interval = 1.0

    prepares_datasets = True  # the tasks only read the demos the sweep made before submitting

    def __init__(self, address: str | None = None, workers: int | None = None, gpus: float | None = None,
                 cpus: float = 1, temp_dir: str | None = None, loggers: tuple[str, ...] = ()):
        ray = _import("ray", "ray")
        self.ray = ray
        self.started_here = not ray.is_initialized()
        if self.started_here:
            kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address:
                kwargs["address"] = address
                # a cluster's workers inherit `ray start`'s environment, not ours: send what a run reads
                kwargs["runtime_env"] = {"env_vars": {k: os.environ[k] for k in RUN_ENV if k in os.environ}}
            else:
                kwargs["num_cpus"] = workers or os.cpu_count()
                if temp_dir:
                    kwargs["_temp_dir"] = str(temp_dir)
            if address:
                _check_reachable(address)
            try:
                ray.init(**kwargs)
            except ConnectionError as exc:  # no cluster at that address (or it is not a Ray head)
                raise UserError(f"--ray-address {address}: no Ray cluster reachable there "
                                f"({str(exc).splitlines()[0][:160]}); start one with `ray start --head`") from None
        if gpus is None:
            gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1) // cpus))
        self.resources = {"num_cpus": cpus, "num_gpus": gpus}  # what each run asks the cluster for
        self.remote = ray.remote(**self.resources, max_retries=0)(_ray_task)
        self.loggers = tuple(loggers)

    def submit(self, run_dirs: list[Path]) -> list[RayHandle]:
        given = max(1, int(self.resources["num_cpus"]))  # --cpus: the cores each task asked the cluster for
        return [RayHandle(Path(d), self.remote.remote(str(d), self.loggers, given), self.ray) for d in run_dirs]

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


BACKEND_PACKAGE = {"slurm": "submitit", "ray": "ray"}


def check(name: str, workers: int | None = None, *, time_min: int | None = None, cpus: int | None = None,
          gpus: int | None = None, slurm_options: list[str] | None = None, mem_gb: int | None = None) -> None:
    """The executor name, its package and its options, checked at planning (so --dry-run reports them and nothing
    is written for a sweep that could not start). Finds the package without importing it (Ray is slow)."""
    import importlib.util

    if name not in NAMES:
        raise unknown("executor", name, NAMES)
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be at least 1, not {workers}")
    if mem_gb is not None and name != "slurm":
        raise UserError(f"--mem applies to --executor slurm only, not {name!r}")
    for flag, value in (("--time", time_min), ("--cpus", cpus), ("--mem", mem_gb)):
        if value is not None and value < 1:
            raise UserError(f"{flag} must be at least 1, not {value}")
    if gpus is not None and not 0 <= gpus <= 1:  # a run trains on one device: N > 1 would leave N - 1 idle
        raise UserError(f"--gpus {gpus}: a run trains on one GPU; allowed: 0 or 1 (more runs at once: --workers)")
    parse_slurm_options(slurm_options)
    module = BACKEND_PACKAGE.get(name)
    if module is not None and importlib.util.find_spec(module) is None:
        raise UserError(f"--executor {name} needs the {module} package: pip install 'omp-bench[{name}]'")


def make(name: str, *, workers: int | None = None, folder: Path | None = None, loggers: tuple[str, ...] = (),
         partition: str | None = None, time_min: int | None = None, gpus: int | None = None,
         cpus: int | None = None, cluster: str | None = None, address: str | None = None,
         temp_dir: str | None = None, slurm_options: list[str] | None = None, mem_gb: int | None = None) -> Executor:
    """The executor for a `--executor` name, with the options that apply to it (mem_gb: Slurm's --mem; the
    CLI passes core.budget's estimate unless --mem says otherwise)."""
    check(name, workers, time_min=time_min, cpus=cpus, gpus=gpus, slurm_options=slurm_options)
    if name == "local":
        return LocalExecutor(workers, loggers=loggers)
    if name == "slurm":
        if folder is None:
            raise ValueError("the slurm executor needs a folder for submitit's logs")
        return SubmititExecutor(folder, workers, partition=partition, time_min=time_min or 24 * 60,
                                gpus=gpus, cpus=cpus or 2, mem_gb=mem_gb, cluster=cluster,
                                loggers=loggers, options=parse_slurm_options(slurm_options))
    return RayExecutor(address, workers, gpus, cpus=cpus or 1, temp_dir=temp_dir, loggers=loggers)
