"""A small mutation run: `make test-mutants` (or `python tests/mutants/run.py [--only TEXT] [--list]`).

Each mutant of tests/mutants/mutants.toml is a textual patch of one file. For each, the repository's files (git's
tracked and untracked-but-not-ignored files, so uncommitted tests count) are copied to a temporary folder, the
patch is applied there, and the tests that own the code run there with that copy first on PYTHONPATH (checked: the
run stops if `import omp_bench` would load anything else). The working tree is never written, so a run killed
half-way leaves no mutated file behind.

killed: a test failed on the mutant (and, unless --no-baseline, the same tests pass on an unpatched copy, so the
failure is the mutant's). survived: every test passed, the tests cannot tell the mutation from the real code.
A pattern that no longer matches the code (it was rewritten) is an error, never a silent pass. Exit status 0 when
every mutant is killed, 1 otherwise. docs/testing.md says how to add a mutant.
"""
from __future__ import annotations

import argparse
import difflib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
LIST = HERE / "mutants.toml"
TIMEOUT_S = 900  # a mutant that makes its tests hang counts as killed once they run this long


class PatternNotFound(Exception):
    pass


@dataclass
class Edit:
    find: str
    replace: str
    count: int | str = 1  # how many matches it must have; "any": one or more


@dataclass
class Mutant:
    name: str
    file: str
    tests: list[str]
    edits: list[Edit]

    def apply(self, text: str) -> str:
        """The file's text with every edit applied; PatternNotFound when an edit matches other than it must."""
        for e in self.edits:
            found = len(re.findall(e.find, text, flags=re.MULTILINE))
            if found == 0 or (e.count != "any" and found != int(e.count)):
                want = "at least 1" if e.count == "any" else str(e.count)
                raise PatternNotFound(f"mutant pattern not found in {self.file}: {e.find!r} matches {found} "
                                      f"time(s), {want} expected (was the code rewritten? update "
                                      f"{LIST.relative_to(ROOT)})")
            text = re.sub(e.find, e.replace, text, flags=re.MULTILINE)
        return text


def load(path: Path = LIST) -> list[Mutant]:
    data = tomllib.loads(path.read_text())
    return [Mutant(m["name"], m["file"], list(m["tests"]), [Edit(**e) for e in m["edit"]])
            for m in data["mutant"]]


def repo_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, check=True).stdout
    return [f for f in out.decode().split("\0") if f and (ROOT / f).is_file()]


def copy_tree(dest: Path, files: list[str]) -> None:
    for f in files:
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dest / f, follow_symlinks=False)


def environment(copy: Path, cache: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(copy)] + ([os.environ["PYTHONPATH"]]
                                                                     if os.environ.get("PYTHONPATH") else [])),
               PYTHONDONTWRITEBYTECODE="1")
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("OMP_BENCH_CACHE", str(cache))  # one demo cache for all the runs (the demos are not mutated)
    return env


def check_imports_from(copy: Path, env: dict) -> None:
    out = subprocess.run([sys.executable, "-c", "import omp_bench; print(omp_bench.__file__)"], cwd=copy, env=env,
                         capture_output=True, text=True)
    loaded = Path(out.stdout.strip() or "?").resolve()
    if out.returncode != 0 or copy.resolve() not in loaded.parents:
        sys.exit(f"error: `import omp_bench` in the mutated copy loads {loaded}, not the copy in {copy}: "
                 f"nothing would be tested\n{out.stderr[-2000:]}")


def run_tests(copy: Path, tests: list[str], env: dict, timeout: float) -> tuple[int | None, str]:
    """pytest's exit status (None: it ran past `timeout`) and its output."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-rf", "-p", "no:cacheprovider",
           f"--basetemp={copy.parent / 'pytest'}", *tests]
    try:
        res = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout or ""
        return None, out.decode(errors="replace") if isinstance(out, bytes) else out
    return res.returncode, res.stdout + res.stderr


def first_failure(output: str) -> str:
    for line in output.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" - ")[0].split(" ", 1)[1]
    return "?"


def run_in_copy(files: list[str], cache: Path, mutant: Mutant | None, tests: list[str], timeout: float):
    """Run `tests` on a fresh copy of the repository, patched by `mutant` (None: unpatched)."""
    with tempfile.TemporaryDirectory(prefix="omp-mutant-") as tmp:
        copy = Path(tmp) / "repo"
        copy_tree(copy, files)
        if mutant is not None:
            target = copy / mutant.file
            target.write_text(mutant.apply(target.read_text()))
        env = environment(copy, cache)
        check_imports_from(copy, env)
        return run_tests(copy, tests, env, timeout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", default=[], help="run the mutants whose name contains TEXT")
    ap.add_argument("--list", action="store_true", help="list the mutants and check their patterns, run nothing")
    ap.add_argument("--no-baseline", action="store_true",
                    help="do not rerun a killed mutant's tests on an unpatched copy")
    ap.add_argument("--timeout", type=float, default=TIMEOUT_S, help="seconds a mutant's tests may run")
    args = ap.parse_args(argv)
    mutants = [m for m in load() if not args.only or any(t.lower() in m.name.lower() for t in args.only)]
    if not mutants:
        print(f"no mutant matches {args.only}", file=sys.stderr)
        return 2
    # every pattern is checked against the working tree first: a stale one fails before anything runs
    problems = []
    for m in mutants:
        try:
            m.apply((ROOT / m.file).read_text())
        except (PatternNotFound, FileNotFoundError) as exc:
            problems.append(f"{m.name}: {exc}")
    if args.list or problems:
        for m in mutants:
            print(f"{m.name}\n    {m.file}; tests: {' '.join(m.tests)}")
            if m.file not in " ".join(problems):
                text = (ROOT / m.file).read_text()
                diff = difflib.unified_diff(text.splitlines(), m.apply(text).splitlines(), lineterm="", n=0)
                print("\n".join(f"    {line}" for line in list(diff)[2:]))
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        return 1 if problems else 0
    files = repo_files()
    results = []
    with tempfile.TemporaryDirectory(prefix="omp-mutant-cache-") as cache:
        for m in mutants:
            t0 = time.time()
            rc, out = run_in_copy(files, Path(cache), m, m.tests, args.timeout)
            if rc is None:
                verdict = f"killed (its tests ran past {args.timeout:.0f} s)"
            elif rc == 1:
                verdict = f"killed by {first_failure(out)}"
                if not args.no_baseline:
                    base_rc, base_out = run_in_copy(files, Path(cache), None, m.tests, args.timeout)
                    if base_rc != 0:
                        verdict = f"error: its tests fail without the mutant too ({first_failure(base_out)})"
            elif rc == 0:
                verdict = "SURVIVED"
            else:  # 2 interrupted, 3 internal error, 4 usage (e.g. a test id that no longer exists), 5 none ran
                verdict = f"error: pytest exited {rc}\n{out[-1500:]}"
            results.append(verdict)
            head, _, detail = verdict.partition("\n")
            print(f"{m.name} ({time.time() - t0:.0f} s): {head}", flush=True)
            if detail:
                print(detail, flush=True)
    killed = sum(v.startswith("killed") for v in results)
    survived = sum(v == "SURVIVED" for v in results)
    errors = len(results) - killed - survived
    print(f"{killed} killed, {survived} survived, {errors} errors, of {len(results)} mutants")
    return 0 if killed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
