"""The environment stack every reported number carries: package versions, device, threads, float32 precision."""
from __future__ import annotations

import platform
from importlib import metadata

PACKAGES = ("torch", "numpy", "mujoco", "metaworld", "gymnasium", "gymnasium-robotics", "zarr", "fpsample", "numba",
            "diffusers", "omp-bench")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def device_name(device: str) -> str:
    import torch

    if str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return f"cpu ({platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores)"


def stack(device: str, autocast: str | None = None, requested: str | None = None,
          dde_precision: str | None = None, conv_impl: str | None = None, task: str | None = None) -> dict:
    """`autocast`: the dtype a run's forward passes are autocast to (train.amp: "bf16"), None when they are not.
    `requested`: the device setting `device` was resolved from; for `auto`, what it chose and why is recorded.
    `dde_precision`: an OMP-DDE run's objective.dde_precision (its difference passes), None for a JVP or others.
    `conv_impl`: the network's resolved convolution form, which decides the convolutions' precision.
    `task`: a plugin task (gym:...) adds `task_source`, the module and distribution its environment comes from."""
    import torch

    from omp_bench.core.precision import effective
    from omp_bench.core.preflight import auto_choice

    record = {"versions": versions(), "device": str(device), "device_name": device_name(device),
              "torch_threads": torch.get_num_threads(), "platform": platform.platform(),
              "precision": {**effective(device, conv_impl), "autocast": autocast, "dde_precision": dde_precision}}
    if task is not None:
        from omp_bench.envs import gym_tasks

        if gym_tasks.is_plugin(task):
            record["task_source"] = gym_tasks.source(task)
    if requested is not None:
        record["device_requested"] = str(requested)
        if requested == "auto":
            record["device_choice"] = f"auto -> {device}: {auto_choice()[1]}"
    return record


def resolve_device(requested: str) -> str:
    """auto -> cuda when available, else cpu; a device this machine does not have is a UserError."""
    from omp_bench.core.preflight import device

    return device(requested)
