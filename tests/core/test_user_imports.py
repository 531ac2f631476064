"""The user's code named as `module:attribute` (a method plugin, a task plugin's module or entry point, data.expert)
is loaded by one piece, core/imports.py: every refusal is one line that begins with what was being loaded and
names the bad value, the same for each of its callers."""
import re
import sys

import pytest

from omp_bench.core.errors import UserError

USER_MODULE = """
import gymnasium
CONSTANT = 3
def boom():
    raise RuntimeError("the register function broke")
"""


@pytest.fixture
def user_modules(tmp_path, monkeypatch):
    """user_mod (importable), user_broken (raises on import) on sys.path; forgotten again afterwards."""
    (tmp_path / "user_mod.py").write_text(USER_MODULE)
    (tmp_path / "user_broken.py").write_text("raise ValueError('half-written module')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    for name in ("user_mod", "user_broken"):
        sys.modules.pop(name, None)


def expert(ref):
    from omp_bench.core.imports import load_function

    return load_function(ref, f"data.expert={ref!r}")


def method(ref):
    from omp_bench.methods import plugins

    return plugins.load_class(ref, ref, "module path")


def task_module(module):
    from omp_bench.envs import gym_tasks

    return gym_tasks.spec(f"gym:{module}:Nowhere-v0")


def task_entry_point(value):
    from importlib.metadata import EntryPoint

    from omp_bench.envs import gym_tasks

    return gym_tasks._load(EntryPoint("mine", value, gym_tasks.ENTRY_POINT_GROUP))


ENTRY = "entry point 'mine' ({}) of group omp_bench.tasks"
CASES = [
    (expert, "user_mod", "data.expert='user_mod': 'user_mod' is not module:function (e.g. "),
    (expert, "user_mod:", "data.expert='user_mod:': 'user_mod:' is not module:function"),
    (expert, "user-mod:f", "data.expert='user-mod:f': 'user-mod:f' is not module:function"),
    (expert, "user_nowhere:f", "data.expert='user_nowhere:f': cannot import module 'user_nowhere': no module named "
                               "'user_nowhere' (install its package, or run from the folder that holds it)"),
    (expert, "user_broken:f", "data.expert='user_broken:f': importing 'user_broken' raised ValueError: "
                              "half-written module"),
    (expert, "user_mod:nobody", "data.expert='user_mod:nobody': module 'user_mod' has no 'nobody'"),
    (expert, "user_mod:CONSTANT", "data.expert='user_mod:CONSTANT': 'user_mod:CONSTANT' is a int, not a function"),
    (method, "user_mod:A.B", "method 'user_mod:A.B' (module path): 'user_mod:A.B' is not module:Class (e.g. "
                             "mylab.flows:MyFlow"),
    (method, "user_broken:Flow", "method 'user_broken:Flow' (module path): importing 'user_broken' raised "
                                 "ValueError: half-written module"),
    (task_module, "user_nowhere", "task 'gym:user_nowhere:Nowhere-v0': cannot import module 'user_nowhere': no "
                                  "module named 'user_nowhere' (install its package"),
    (task_module, "user_broken", "task 'gym:user_broken:Nowhere-v0': importing 'user_broken' raised ValueError: "
                                 "half-written module"),
    (task_entry_point, "user_nowhere", ENTRY.format("user_nowhere") + ": cannot import module 'user_nowhere'"),
    (task_entry_point, "user_mod:nobody", ENTRY.format("user_mod:nobody") + ": module 'user_mod' has no 'nobody'"),
    (task_entry_point, "user_mod:boom", ENTRY.format("user_mod:boom") + ": calling boom raised RuntimeError: "
                                        "the register function broke"),
]


@pytest.mark.parametrize("load, ref, says", CASES, ids=[f"{load.__name__}-{ref}" for load, ref, _ in CASES])
def test_a_bad_reference_is_one_line_naming_it_in_the_callers_words(user_modules, load, ref, says):
    with pytest.raises(UserError) as refused:
        load(ref)
    message = str(refused.value)
    assert message.startswith(says) and "\n" not in message, message


def test_a_good_reference_loads_for_each_caller(user_modules):
    from omp_bench.core import imports

    assert expert("user_mod:boom").__name__ == "boom"
    assert method("user_mod:CONSTANT") == 3  # what it is, the contract's check says (methods/contract.py)
    assert task_entry_point("user_mod") is None and "user_mod" in sys.modules
    assert [imports.is_module_name(n) for n in ("a.b_c", "a..b", "1a", "a-b")] == [True, False, False, False]
    with pytest.raises(UserError, match=re.escape("task 'gym:a..b:Nowhere-v0': expected gym:<env id> or gym:<module>")):
        task_module("a..b")
