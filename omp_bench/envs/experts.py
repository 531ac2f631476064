"""The Adroit experts: DAPG policies (Rajeswaran et al. 2018) loaded safely, and a numpy MLP that gives their
mean action.

The published files (aravindr93/hand_dapg, `dapg/policies/<task>-v0.pickle`) are plain pickles of mjrl objects
whose tensors use torch's legacy serialization. A pickle can run arbitrary code, so they are never loaded with
`pickle.load`: the bytes must first match the SHA-256 pinned below, and then a restricted unpickler builds only the
classes on an explicit allow-list (mjrl and torch.nn classes become inert stubs that keep their `__dict__`); any
other class is refused with a UserError naming it. mjrl itself is not needed.

Where the files are looked up (first hit wins): $OMP_BENCH_EXPERTS_DIR, the cache (`omp-bench experts install`),
then the copies that ship inside the package (`omp_bench/envs/dapg/`, Apache-2.0, with their provenance and
SHA256SUMS), so a fresh clone or an installed wheel needs no network. Download stays a fallback.
"""
from __future__ import annotations

import collections
import hashlib
import importlib.resources
import io
import os
import pickle
import urllib.request
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from omp_bench.core.errors import UserError, unknown
from omp_bench.core.store import atomic_write_bytes, cache_dir

TASKS = ("hammer", "door", "pen")
REPOSITORY = "aravindr93/hand_dapg"
COMMIT = "9a1de23df6574e1b94e1da742e3326eb1f61c013"
URL_TEMPLATE = f"https://raw.githubusercontent.com/{REPOSITORY}/{COMMIT}/dapg/policies/{{file}}"
# The digests of the files at COMMIT: a file with any other bytes is refused before it is unpickled.
SHA256 = {
    "door": "288dd2131b905e40852d9eb032595bb9b3aa90b0502e9341e6b0e128b803478f",
    "hammer": "14c6b603af09acf87247f8b45d58f9671790d8e4ca0c48c8db5e1f7c98126ef4",
    "pen": "061dba4907a76b83139ae5a8d0809faa9774dd028d12ce869036b620bd728740",
}
ENV_VAR = "OMP_BENCH_EXPERTS_DIR"
# The three published files (160 kB) ship as package data beside this module.
BUNDLED_DIR = Path(str(importlib.resources.files("omp_bench.envs") / "dapg"))
DOWNLOAD_TIMEOUT_S = 60


def file_name(task: str) -> str:
    if task not in TASKS:
        raise unknown("Adroit expert", task, TASKS)
    return f"{task}-v0.pickle"


# -- checksums ------------------------------------------------------------------------------------------------
def verify(task: str, data: bytes, source: str) -> None:
    """Refuse bytes whose SHA-256 is not the pinned one (checked BEFORE anything is unpickled or written)."""
    got = hashlib.sha256(data).hexdigest()
    if got != SHA256[task]:
        raise UserError(f"{source}: SHA-256 {got[:16]}... does not match the pinned digest {SHA256[task][:16]}... "
                        f"of {REPOSITORY}@{COMMIT[:7]} {file_name(task)}; refusing it")


# -- the restricted unpickler ---------------------------------------------------------------------------------
class _Stub:
    """Stands in for an mjrl or torch.nn object: holds its pickled attributes and nothing else."""

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise UserError(f"unexpected pickled state of type {type(state).__name__} for {type(self).__name__}")
        self.__dict__.update(state)


def _stub(name: str) -> type:
    return type(name, (_Stub,), {})


_TORCH_FUNCTIONS = object()  # stands in for torch._C._VariableFunctions: only `getattr(it, 'tanh')` is allowed
_ALLOWED_NONLINEARITIES = {"tanh"}


def _restricted_getattr(obj, name):
    """The pickles store mjrl's nonlinearity as `getattr(torch._C._VariableFunctions, 'tanh')`: keep its name."""
    if obj is _TORCH_FUNCTIONS and name in _ALLOWED_NONLINEARITIES:
        return name
    raise UserError(f"refused to unpickle getattr({obj!r}, {name!r}): not in the expert allow-list")


def _load_legacy_storage(data: bytes):
    """torch.storage._load_from_bytes without its arbitrary unpickling: torch's own weights-only loader."""
    import torch

    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _numpy_multiarray():
    try:  # numpy 2
        from numpy._core import multiarray
    except ImportError:  # numpy 1
        from numpy.core import multiarray
    return multiarray


def _allow_list() -> dict[tuple[str, str], object]:
    import torch._utils

    multiarray = _numpy_multiarray()
    return {
        ("mjrl.policies.gaussian_mlp", "MLP"): _stub("MLP"),
        ("mjrl.utils.fc_network", "FCNetwork"): _stub("FCNetwork"),
        ("torch.nn.modules.container", "ModuleList"): _stub("ModuleList"),
        ("torch.nn.modules.linear", "Linear"): _stub("Linear"),
        ("torch.nn.backends.thnn", "_get_thnn_function_backend"): lambda: None,  # removed from torch long ago
        ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch.storage", "_load_from_bytes"): _load_legacy_storage,
        ("torch._C", "_VariableFunctions"): _TORCH_FUNCTIONS,
        ("builtins", "getattr"): _restricted_getattr,
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("numpy.core.multiarray", "_reconstruct"): multiarray._reconstruct,
        ("numpy.core.multiarray", "scalar"): multiarray.scalar,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }


class RestrictedUnpickler(pickle.Unpickler):
    """Builds only what the DAPG pickles need; anything else is a UserError naming the refused class."""

    def __init__(self, file, source: str):
        super().__init__(file)
        self.source = source
        self.allowed = _allow_list()

    def find_class(self, module: str, name: str):
        try:
            return self.allowed[(module, name)]
        except KeyError:
            raise UserError(f"{self.source}: refused to unpickle {module}.{name}: not in the expert allow-list") \
                from None

    def persistent_load(self, pid):
        raise UserError(f"{self.source}: refused a persistent id in the pickle: not in the expert allow-list")


# -- the policy -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MLPPolicy:
    """mjrl's FCNetwork: x = (obs - in_shift) / (in_scale + 1e-8); tanh hidden layers; the mean action is
    (W x + b) * out_scale + out_shift. float32 like mjrl's torch forward."""

    weights: tuple[np.ndarray, ...]  # (out, in), like nn.Linear
    biases: tuple[np.ndarray, ...]
    in_shift: np.ndarray
    in_scale: np.ndarray
    out_shift: np.ndarray
    out_scale: np.ndarray

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.weights[-1].shape[0])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = (np.asarray(obs, dtype=np.float32) - self.in_shift) / (self.in_scale + np.float32(1e-8))
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            x = np.tanh(w @ x + b)
        return (self.weights[-1] @ x + self.biases[-1]) * self.out_scale + self.out_shift


def _as_f32(t) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(t.detach().cpu().numpy() if hasattr(t, "detach") else t,
                                           dtype=np.float32))


def _policy_from_stub(obj, source: str) -> MLPPolicy:
    """Read the weights out of the stubbed mjrl objects, checking the structure the README documents."""
    try:
        model = obj.model
        layers = model._modules["fc_layers"]._modules
        params = [layers[k]._parameters for k in sorted(layers, key=int)]
        if model.nonlinearity != "tanh" or not params:
            raise ValueError("not a tanh FCNetwork")
        weights = tuple(_as_f32(p["weight"]) for p in params)
        biases = tuple(_as_f32(p["bias"]) for p in params)
        policy = MLPPolicy(weights, biases, _as_f32(model.in_shift), _as_f32(model.in_scale),
                           _as_f32(model.out_shift), _as_f32(model.out_scale))
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{source}: not a DAPG mjrl MLP policy ({type(exc).__name__}: {exc})") from None
    for (w, b), nxt in zip(zip(weights, biases), weights[1:] + (None,)):
        if b.shape != (w.shape[0],) or (nxt is not None and nxt.shape[1] != w.shape[0]):
            raise UserError(f"{source}: inconsistent layer shapes in the DAPG policy")
    return policy


def parse_policy(data: bytes, source: str) -> MLPPolicy:
    """Unpickle (restricted) verified bytes into an MLPPolicy. Callers verify the checksum first."""
    try:
        obj = RestrictedUnpickler(io.BytesIO(data), source).load()
    except UserError:
        raise
    except Exception as exc:  # a truncated or malformed pickle
        raise UserError(f"{source}: cannot unpickle the DAPG policy ({type(exc).__name__}: {exc})") from None
    return _policy_from_stub(obj, source)


def load_bytes(task: str, data: bytes, source: str) -> MLPPolicy:
    verify(task, data, source)
    return parse_policy(data, source)


# -- finding, installing --------------------------------------------------------------------------------------
def search_path() -> list[Path]:
    dirs = []
    if os.environ.get(ENV_VAR):
        dirs.append(Path(os.environ[ENV_VAR]).expanduser())
    dirs.append(cache_dir("experts"))
    dirs.append(BUNDLED_DIR)
    return dirs


def find(task: str) -> Path:
    name = file_name(task)
    dirs = search_path()
    for d in dirs:
        if (d / name).is_file():
            return d / name
    raise UserError(f"no DAPG expert {name} for adroit-{task}; looked in: {', '.join(map(str, dirs))}. "
                    f"Run `omp-bench experts install` (downloads from {REPOSITORY}) or "
                    f"`omp-bench experts install --from DIR`, or set {ENV_VAR}")


@lru_cache(maxsize=None)
def _load_cached(path: str, mtime_ns: int, task: str) -> MLPPolicy:
    return load_bytes(task, Path(path).read_bytes(), path)


def load(task: str) -> MLPPolicy:
    """The verified expert for an Adroit task (found on the search path; parsed once per process)."""
    path = find(task)
    return _load_cached(str(path), path.stat().st_mtime_ns, task)


def download(task: str, url_template: str = URL_TEMPLATE) -> bytes:
    """The file's bytes from the public repository at the pinned commit (not verified here)."""
    url = url_template.format(file=file_name(task))
    try:
        with urllib.request.urlopen(url, timeout=DOWNLOAD_TIMEOUT_S) as response:
            return response.read()
    except OSError as exc:
        raise UserError(f"cannot download {url}: {exc}; get the files another way and use --from DIR") from None


def install(source: Path | None = None, tasks: tuple[str, ...] = TASKS, url_template: str = URL_TEMPLATE,
            dest: Path | None = None) -> list[Path]:
    """Copy (source given) or download the experts into the cache. Every file is read, checksummed and parsed by
    the restricted unpickler first; only when all pass is anything written, so a refused file writes nothing."""
    blobs = {}
    for task in tasks:
        if source is not None:
            path = Path(source).expanduser() / file_name(task)
            if not path.is_file():
                raise UserError(f"missing expert file {path}")
            data, where = path.read_bytes(), str(path)
        else:
            data, where = download(task, url_template), url_template.format(file=file_name(task))
        load_bytes(task, data, where)  # checksum, then the restricted unpickler
        blobs[task] = data
    dest = Path(dest) if dest is not None else cache_dir("experts")
    written = []
    for task, data in blobs.items():
        atomic_write_bytes(dest / file_name(task), data)
        written.append(dest / file_name(task))
    return written

