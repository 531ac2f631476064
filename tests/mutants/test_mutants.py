"""The mutation run's own checks, in `make test`: every mutant still matches the code it mutates (a rewrite that
breaks a pattern fails here, in the change that made it, not weeks later in `make test-mutants`), and a pattern
must match exactly as often as it says."""
import importlib.util
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("mutation_run", HERE / "run.py")
mutation_run = sys.modules["mutation_run"] = importlib.util.module_from_spec(_spec)  # dataclasses look it up
_spec.loader.exec_module(mutation_run)
MUTANTS = mutation_run.load()


@pytest.mark.parametrize("mutant", MUTANTS, ids=[m.name for m in MUTANTS])
def test_every_mutant_still_matches_the_code_and_changes_it(mutant):
    text = (mutation_run.ROOT / mutant.file).read_text()
    assert mutant.apply(text) != text  # raises PatternNotFound, naming the pattern, when the code was rewritten
    assert mutant.tests and all(not t.startswith("tests/") or (mutation_run.ROOT / t.split("::")[0]).exists()
                                for t in mutant.tests), mutant.tests


def test_a_pattern_matches_as_often_as_it_says():
    Edit, Mutant, NotFound = mutation_run.Edit, mutation_run.Mutant, mutation_run.PatternNotFound
    text = "a = f(x)\nb = f(y)\n"
    assert Mutant("m", "f.py", ["t"], [Edit(r"f\((\w)\)", r"g(\1)", "any")]).apply(text) == "a = g(x)\nb = g(y)\n"
    assert Mutant("m", "f.py", ["t"], [Edit(r"b = f", "b = g")]).apply(text) == "a = f(x)\nb = g(y)\n"
    for edit in (Edit(r"f\(", "g("), Edit(r"h\(", "g("), Edit(r"h\(", "g(", "any")):  # twice, never, never
        with pytest.raises(NotFound, match="mutant pattern not found in f.py"):
            Mutant("m", "f.py", ["t"], [edit]).apply(text)
