"""Packaging. The wheel's configuration takes every package and every dependency the code imports; and the built
wheel works on its own: installed into a fresh environment outside the source tree, the commands find
the shipped suites, profiles, grids, published tables and DAPG experts, and a smoke run trains and evaluates. And
the editable install (`make install`) reads the clone's own folders.

Nothing is downloaded: the wheel is built without build isolation and installed without dependencies, and the fresh
environment borrows the heavy dependencies (torch, MuJoCo, ...) from this interpreter's site-packages through a
.pth file. A .pth file in a borrowed folder is not processed, so the source tree's editable finder stays out, and
PYTHONPATH is cleared, so nothing can import omp_bench from the tree.
"""
import ast
import importlib.metadata
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import setuptools
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
# what a build reads: the project file, its readme, the packages and the folders mapped into them
BUILD_INPUTS = ["pyproject.toml", "README.md", "omp_bench", "baselines", "suites", "results/paper"]


def _run(cmd, cwd, env, timeout=300):
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{cmd} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout


def _copy_tree(tmp_path: Path) -> Path:
    """The build inputs copied out, so a build leaves no build/ or egg-info behind in the checkout."""
    src = tmp_path / "src"
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    return src


def _build_wheel(tmp_path: Path) -> Path:
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp_path / "dist",
          _copy_tree(tmp_path)], cwd=tmp_path, env=os.environ)
    (wheel,) = (tmp_path / "dist").glob("omp_bench-*.whl")
    return wheel


def _fresh_env(tmp_path: Path) -> tuple[Path, dict]:
    """A venv with no packages of its own and an environment without PYTHONPATH (which would let the tree's own
    omp_bench, or its egg-info, stand in for the installed one)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True, timeout=120)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "OMP_BENCH_SUITES")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return venv, env


def _borrow_dependencies(venv: Path, env: dict) -> None:
    target = _run([venv / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                  venv, env).strip()
    # this interpreter's site folders: its venv's and, for a venv made with --system-site-packages, the base's
    borrowed = {p for p in [*site.getsitepackages(), site.getusersitepackages() if site.ENABLE_USER_SITE else ""]
                if p and Path(p).is_dir()}
    (Path(target) / "borrowed-dependencies.pth").write_text("".join(f"{p}\n" for p in sorted(borrowed)))


def _pip_into(venv: Path, env: dict, *args) -> None:
    """This interpreter's pip installs into the fresh environment (which has none of its own)."""
    _run([sys.executable, "-m", "pip", "--python", venv / "bin" / "python", "install", "-q", "--no-deps",
          "--no-index", *args], cwd=venv.parent, env=env)


def _project() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _third_party_imports() -> dict[str, str]:
    """Top-level module -> a file importing it, for every absolute import in the packages that is neither the
    standard library nor the project's own."""
    own = {"omp_bench", "baselines"}
    found: dict[str, str] = {}
    for path in sorted([*(ROOT / "omp_bench").rglob("*.py"), *(ROOT / "baselines").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                modules = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for m in modules:
                top = m.split(".")[0]
                if top not in own and top not in sys.stdlib_module_names:
                    found.setdefault(top, str(path.relative_to(ROOT)))
    return found


def _norm(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "-")


def test_every_code_package_and_data_folder_is_in_the_wheel_configuration():
    """pyproject lists packages by hand (discovery cannot see the mapped folders): a new subpackage missing from
    the list would be missing from the wheel."""
    from omp_bench.core import resources

    tool = _project()["tool"]["setuptools"]
    listed = set(tool["packages"])
    assert set(setuptools.find_packages(str(ROOT), include=["omp_bench*", "baselines*"])) <= listed
    mapped = tool["package-dir"]
    assert mapped == {"omp_bench.suites": "suites", "omp_bench.paper": "results/paper"}
    for sub in resources.KIND_FOLDERS.values():
        if sub:
            assert f"omp_bench.suites.{sub}" in listed and (ROOT / "suites" / sub).is_dir()
    for package in listed:  # every listed package is a real folder; a data folder has its files named
        folder = next((ROOT / mapped[m] / package[len(m) + 1:].replace(".", "/") for m in mapped
                       if package == m or package.startswith(m + ".")), ROOT / package.replace(".", "/"))
        assert folder.is_dir(), package
        if not (folder / "__init__.py").exists():
            assert tool["package-data"][package], package


def test_every_third_party_import_is_a_declared_dependency():
    """A wheel installed with pip gets only what pyproject declares (the other tests borrow this environment's
    packages, so they would not notice a missing one). Declared itself, in the dependencies or an extra: one that
    only arrives through another package (numcodecs through zarr, seaborn through rliable) goes when that
    package's own requirements change."""
    project = _project()["project"]
    declared = {_norm(Requirement(r).name) for r in [*project["dependencies"], *(
        r for extra in project["optional-dependencies"].values() for r in extra)]}
    distributions = importlib.metadata.packages_distributions()
    missing = {module: where for module, where in _third_party_imports().items()
               if not {_norm(d) for d in distributions.get(module, [module])} & declared}
    assert not missing, f"imported but not declared in pyproject (module: a file importing it): {missing}"


@pytest.mark.slow
def test_the_wheel_installed_outside_the_tree_runs_the_commands_and_a_smoke_job(tmp_path):
    wheel = _build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"omp_bench/suites/{p.relative_to(ROOT / 'suites')}" for p in (ROOT / "suites").rglob("*.yaml")}
    shipped |= {f"omp_bench/paper/{p.name}" for p in (ROOT / "results" / "paper").glob("*.csv")}
    shipped |= {f"omp_bench/envs/dapg/{n}" for n in ("hammer-v0.pickle", "door-v0.pickle", "pen-v0.pickle",
                                                      "SHA256SUMS", "LICENSE")}
    shipped |= {f"omp_bench/report/templates/{p.name}" for p in (ROOT / "omp_bench/report/templates").iterdir()
                if p.suffix in (".html", ".css", ".js")}  # the results site's pages (omp-bench report)
    assert {"omp_bench/suites/profiles/smoke.yaml", "omp_bench/suites/ablations/loss.yaml",
            "omp_bench/report/templates/index.html"} <= shipped
    assert shipped <= names, sorted(shipped - names)

    venv, env = _fresh_env(tmp_path)
    _pip_into(venv, env, wheel)  # before the borrowing, which would show the tree's editable omp-bench as installed
    _borrow_dependencies(venv, env)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    omp_bench = venv / "bin" / "omp-bench"

    where = _run([venv / "bin" / "python", "-c", "import omp_bench, baselines; from omp_bench.envs import experts; "
                  "from omp_bench.core import resources; print(omp_bench.__file__, baselines.__file__, "
                  "experts.BUNDLED_DIR, resources.checkout_root(), resources.suites_dir())"], elsewhere, env)
    assert str(ROOT) not in where and where.count(str(venv)) == 4 and " None " in where, where

    listed = _run([omp_bench, "list", "suites"], elsewhere, env)
    assert all(s in listed for s in ("paper", "smoke", "metaworld-hard", "adroit")), listed
    assert all(p in _run([omp_bench, "list", "profiles"], elsewhere, env) for p in ("paper", "quick", "smoke"))
    assert "epsilon" in _run([omp_bench, "list", "grids"], elsewhere, env)
    assert all(m in _run([omp_bench, "list", "methods"], elsewhere, env) for m in ("omp-dde", "mp1", "dp3"))
    # with an empty cache the Adroit experts load from the wheel's copies (their SHA-256 checked), no download
    bare = {**{k: v for k, v in env.items() if k != "OMP_BENCH_EXPERTS_DIR"}, "OMP_BENCH_CACHE": str(tmp_path / "bare")}
    _run([venv / "bin" / "python", "-c", "from omp_bench.envs import experts\nfor t in experts.TASKS:\n"
          "    assert experts.find(t).parent == experts.BUNDLED_DIR, experts.find(t)\n    experts.load(t)"],
         elsewhere, bare)

    _run([omp_bench, "train", "--method", "omp-dde", "--task", "metaworld-reach", "--profile", "smoke", "--set",
          "train.epochs=1", "--set", "eval.episodes=1", "--quiet"], elsewhere, env, timeout=600)
    run_dir = elsewhere / "results" / "runs" / "single" / "omp-dde" / "metaworld-reach" / "seed0"
    assert (run_dir / "eval.jsonl").read_text().strip()

    table = _run([omp_bench, "table", "--paper"], elsewhere, env)
    assert "OMP-DDE" in table and "paper" in table.lower(), table


@pytest.mark.slow
def test_the_editable_install_reads_the_clones_own_folders(tmp_path):
    """What `make install` does (pip install -e), into a fresh environment: the commands read the clone's suites/
    and results/paper/ from any folder (setuptools' editable finder cannot import the mapped data folders)."""
    src = _copy_tree(tmp_path)
    (src / "suites" / "profiles" / "extra.yaml").write_text("description: only in this clone\n")
    venv, env = _fresh_env(tmp_path)
    _borrow_dependencies(venv, env)  # first: the editable build runs setuptools in the fresh environment
    _pip_into(venv, env, "--no-build-isolation", "-e", src)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = _run([venv / "bin" / "python", "-c", "import omp_bench; from omp_bench.core import resources; "
                  "print(omp_bench.__file__, resources.suites_dir(), resources.paper_dir())"], elsewhere, env).split()
    assert where == [str(src / "omp_bench" / "__init__.py"), str(src / "suites"), str(src / "results" / "paper")]
    profiles = _run([venv / "bin" / "omp-bench", "list", "profiles"], elsewhere, env)
    assert "extra" in profiles and "only in this clone" in profiles, profiles
