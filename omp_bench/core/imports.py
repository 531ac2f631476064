"""User code named on the command line or in a config as `module:attribute` (an expert function, a plugin)."""
from __future__ import annotations

import importlib
import os
import sys

from omp_bench.core.errors import UserError


def first_line(exc: Exception) -> str:
    """`Type: first line of the message`, for one-line errors about the user's own code."""
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def import_module(module: str):
    """importlib.import_module, with the working directory importable as under `python -m`: a module beside the
    command is found from the console script too (whose sys.path does not hold the working directory). When it
    is found only there, the working directory joins PYTHONPATH, which the sweep's workers inherit (local
    processes; sbatch's default --export=ALL; Ray's runtime_env, executors.RUN_ENV)."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        cwd = os.getcwd()
        if exc.name != module.split(".")[0] or cwd in sys.path or "" in sys.path:
            raise
    sys.path.insert(0, cwd)
    loaded = importlib.import_module(module)
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (cwd, os.environ.get("PYTHONPATH")) if p)
    return loaded


def load_object(ref: str, what: str):
    """The attribute `ref` = module:attribute names; a one-line UserError naming `what` (e.g. data.expert) when
    the module cannot be imported or lacks it."""
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise UserError(f"{what}={ref!r} must be module:attribute")
    try:
        loaded = import_module(module)
    except Exception as exc:  # whatever the user's module raises on import
        raise UserError(f"{what}={ref!r}: cannot import module {module!r} ({first_line(exc)})") from None
    try:
        return getattr(loaded, attr)
    except AttributeError:
        raise UserError(f"{what}={ref!r}: module {module!r} has no {attr!r}") from None


def load_function(ref: str, what: str):
    """load_object, refused in one line unless what it names can be called."""
    fn = load_object(ref, what)
    if not callable(fn):
        raise UserError(f"{what}={ref!r} is a {type(fn).__name__}, not a function")
    return fn
