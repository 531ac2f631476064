"""Where the shipped YAML files (task suites, protocol profiles, ablation grids) and the published tables are read.

The files live where users look for them, in the top-level `suites/` and `results/paper/` of a checkout. The wheel
carries the same folders as package data: pyproject maps them onto `omp_bench/suites` and `omp_bench/paper`
(`[tool.setuptools.package-dir]`), so nothing is copied or linked in the source tree. Reading them:
- from a checkout (omp_bench imported from a folder beside pyproject.toml and suites/: PYTHONPATH, `pip install
  -e`, pytest in the clone) the checkout's own folders are read. This is needed, not only convenient: setuptools'
  editable finder cannot import a data folder mapped under a regular package (`omp_bench.suites` without an
  `__init__.py`), and it would point every worktree at the one clone the venv was installed from;
- from an installed wheel, `importlib.resources` gives the package-data folders.

Beside the shipped files, a user names their own file by path (`--profile my.yaml`, `--suite ./mine.yaml`,
`--grid ~/grids/g.yaml`), or drops YAML files into folders of their own listed in $OMP_BENCH_SUITES
(os.pathsep-separated, each laid out like suites/: suites at the top, profiles/ and ablations/ below). Those
folders are searched first, so a user's file of the same name wins over the shipped one.
"""
from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

from omp_bench.core.errors import UserError, unknown

USER_FOLDERS_ENV = "OMP_BENCH_SUITES"
# kind -> its subfolder of suites/ (a suite sits at the top)
KIND_FOLDERS = {"suite": "", "profile": "profiles", "grid": "ablations"}
YAML_SUFFIXES = (".yaml", ".yml")

_PACKAGE = Path(__file__).resolve().parents[1]  # the imported omp_bench folder


def checkout_root() -> Path | None:
    """The source checkout omp_bench is imported from, or None when it runs from an installed wheel."""
    root = _PACKAGE.parent
    return root if (root / "pyproject.toml").is_file() and (root / "suites").is_dir() else None


def _package_data(name: str) -> Path:
    # pip installs wheels unpacked, so the package data are real files: commands print their paths and the
    # readers open them directly (a zip import is not supported).
    return Path(str(importlib.resources.files("omp_bench") / name))


def suites_dir() -> Path:
    """The shipped suites folder (profiles/ and ablations/ inside it)."""
    root = checkout_root()
    path = root / "suites" if root else _package_data("suites")
    if not path.is_dir():  # a wheel built without its package data: say so rather than list no names
        raise UserError(f"the shipped suites folder is missing: {path} (reinstall omp-bench)")
    return path


def paper_dir() -> Path:
    """The paper's published tables as CSV."""
    root = checkout_root()
    return root / "results" / "paper" if root else _package_data("paper")


def user_folders() -> list[Path]:
    """The user's own suite folders from $OMP_BENCH_SUITES, in order; a listed folder that is missing is an error."""
    out = []
    for entry in os.environ.get(USER_FOLDERS_ENV, "").split(os.pathsep):
        if not entry.strip():
            continue
        folder = Path(entry).expanduser()
        if not folder.is_dir():
            raise UserError(f"${USER_FOLDERS_ENV} names {entry!r}, which is not a folder")
        out.append(folder)
    return out


def folders(kind: str) -> list[Path]:
    """Where files of this kind ('suite', 'profile', 'grid') are looked up: the user's folders, then the shipped."""
    sub = KIND_FOLDERS[kind]
    return [base / sub if sub else base for base in [*user_folders(), suites_dir()]]


def names(kind: str) -> list[str]:
    """Every name of this kind that can be given without a path."""
    return sorted({p.stem for folder in folders(kind) if folder.is_dir()
                   for p in folder.iterdir() if p.suffix in YAML_SUFFIXES and p.is_file()})


def is_path(name: str) -> bool:
    """A value that names a file rather than a shipped name (it ends in .yaml or .yml)."""
    return str(name).endswith(YAML_SUFFIXES)


def find(kind: str, name: str) -> Path:
    """The YAML file for a name (the first folder holding it) or for a path; else the one-line unknown-name error."""
    if is_path(name):
        path = Path(name).expanduser()
        if not path.is_file():
            raise UserError(f"missing {kind} file: {name}")
        return path
    for folder in folders(kind):
        for suffix in YAML_SUFFIXES:
            path = folder / f"{name}{suffix}"
            if path.is_file():
                return path
    raise unknown(kind, name, names(kind))


def paper_table(name: str) -> Path:
    """A published table (results/paper/<name>)."""
    path = paper_dir() / name
    if not path.is_file():
        raise UserError(f"missing file: {path} (the paper's tables as data)")
    return path


def code_files() -> list[tuple[str, Path]]:
    """The package's own source files (omp_bench and baselines), each with a stable name relative to its install
    location: what a memo of resolved configs depends on, the same from a checkout and from a wheel."""
    import baselines

    out = []
    for package in (_PACKAGE, Path(baselines.__file__).resolve().parent):
        out += [(str(p.relative_to(package.parent)), p) for p in package.rglob("*.py")]
    return sorted(out)
