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
    command is found from the console script too (whose sys.path does not hold the working directory). Whenever
    the module is found there (added here, or already first on sys.path under `python -m` or in a notebook), the
    working directory joins PYTHONPATH, which the sweep's workers inherit (local processes; sbatch's default
    --export=ALL; Ray's runtime_env, executors.RUN_ENV): a worker that starts in another folder (a Ray cluster's)
    imports the same module."""
    cwd = os.getcwd()
    try:
        loaded = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module.split(".")[0] or cwd in sys.path or "" in sys.path:
            raise
        sys.path.insert(0, cwd)
        loaded = importlib.import_module(module)
    top = module.split(".")[0]
    if top != _OWN_PACKAGE and cwd in _found_in(sys.modules[top]):
        _pass_on_to_workers(cwd)
    return loaded


# omp-bench's own modules (a built-in method's objective) come to the workers from their installation, also when a
# command runs in the root of a checkout, where they are found in the working directory as well
_OWN_PACKAGE = __name__.split(".")[0]


def _found_in(top) -> set[str]:
    """The sys.path folders a top-level module or package (namespace packages too) was found in."""
    if hasattr(top, "__path__"):
        return {os.path.dirname(os.path.abspath(p)) for p in top.__path__}
    where = getattr(top, "__file__", None)
    return {os.path.dirname(os.path.abspath(where))} if where else set()


def _pass_on_to_workers(folder: str) -> None:
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if folder not in paths:
        os.environ["PYTHONPATH"] = os.pathsep.join([folder, *paths])


def is_module_name(name: str) -> bool:
    """A dotted module name: identifiers joined by dots (mylab.envs)."""
    return all(part.isidentifier() for part in name.split("."))


def import_user_module(module: str, what: str):
    """import_module for the user's own code: any failure while importing it is theirs to see, in one UserError
    line that begins with `what` is being loaded (e.g. "method 'x' (module path)", "task 'gym:m:Env-v0'")."""
    try:
        return import_module(module)
    except ModuleNotFoundError as exc:
        raise UserError(f"{what}: cannot import module {module!r}: no module named {exc.name!r} (install its "
                        f"package, or run from the folder that holds it)") from None
    except Exception as exc:  # whatever the user's module raises on import: one line, its first
        raise UserError(f"{what}: importing {module!r} raised {first_line(exc)}") from None


def load_object(ref: str, what: str, form: str = "module:attribute", example: str = "mylab.experts:policy"):
    """The attribute `ref` = module:attribute names (a dotted module, a colon, one name of it), imported by
    import_user_module; every refusal is one UserError line beginning with `what` (e.g. data.expert); `form` and
    `example` say what a well-formed reference of this kind looks like."""
    module, sep, attr = ref.partition(":")
    if not (sep and is_module_name(module) and attr.isidentifier()):
        raise UserError(f"{what}: {ref!r} is not {form} (e.g. {example}: a dotted module, a colon, a name it "
                        f"defines)")
    loaded = import_user_module(module, what)
    try:
        return getattr(loaded, attr)
    except AttributeError:
        raise UserError(f"{what}: module {module!r} has no {attr!r}") from None


def load_function(ref: str, what: str):
    """load_object of a module:function, refused in one line unless what it names can be called."""
    fn = load_object(ref, what, "module:function")
    if not callable(fn):
        raise UserError(f"{what}: {ref!r} is a {type(fn).__name__}, not a function")
    return fn


def own_module_command(module: str) -> list[str]:
    """argv of `python -m <module>` (one of omp-bench's own) that runs the omp-bench this process runs, whatever
    folder it starts in. `python -m` puts its working directory first on sys.path, so a child started inside
    another checkout (a second clone, a baseline worktree, its parent folder's `omp_bench/`) would import that
    checkout's code: a run's worker would train with code its sweep never planned with. `-P` (Python 3.11+) leaves
    the working directory out; it stays in where this process found omp-bench there (a source tree run in place,
    not installed), where it is the same code."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # above omp_bench/core/
    safe = sys.version_info >= (3, 11) and os.path.realpath(root) != os.path.realpath(os.getcwd())
    return [sys.executable, *(["-P"] if safe else []), "-m", module]
