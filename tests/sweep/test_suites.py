"""Task suites: the shipped files load with the protocol's counts, bad files and names fail clearly, and every
paper task builds and renders."""
import numpy as np
import pytest

from omp_bench.sweep import suites
from omp_bench.envs import tasks
from omp_bench.core.config import EnvConfig
from omp_bench.core.errors import UserError

SHIPPED = {"adroit": 3, "metaworld-easy": 21, "metaworld-medium": 4, "metaworld-hard": 4, "metaworld-very-hard": 5,
           "paper": 37, "metaworld-all": 50, "smoke": 2}


def test_shipped_suites_load_with_their_sizes():
    assert set(SHIPPED) <= set(suites.available_suites())
    for name, n in SHIPPED.items():
        s = suites.load_suite(name)
        assert s.name == name and len(s.tasks) == n == len(set(s.tasks)) and s.description
        assert set(s.group_of) == set(s.tasks)


def test_paper_suite_is_the_union_of_the_group_suites_in_protocol_order():
    paper = suites.load_suite("paper")
    assert {g: len(ts) for g, ts in paper.groups.items()} == {"adroit": 3, "easy": 21, "medium": 4, "hard": 4,
                                                               "very-hard": 5}
    parts = [suites.load_suite(n).tasks for n in ("adroit", "metaworld-easy", "metaworld-medium", "metaworld-hard",
                                                  "metaworld-very-hard")]
    assert paper.tasks == sum(parts, [])
    assert all(tasks.get(t).in_paper for t in paper.tasks)
    assert paper.tasks[:3] == ["adroit-hammer", "adroit-door", "adroit-pen"]
    # the group of a Meta-World task is its Seo et al. difficulty group
    assert all(paper.group_of[t] == tasks.get(t).group for t in paper.tasks if t.startswith("metaworld-"))


def test_metaworld_all_is_every_v3_task():
    from omp_bench.envs.metaworld import all_tasks

    s = suites.load_suite("metaworld-all")
    assert sorted(t[len("metaworld-"):] for t in s.tasks) == all_tasks()
    assert {g: len(ts) for g, ts in s.groups.items()} == {"easy": 28, "medium": 11, "hard": 6, "very-hard": 5}


def test_a_tasks_list_takes_registry_groups():
    s = suites.load_suite("smoke")
    assert s.tasks == ["metaworld-drawer-close", "adroit-door"]
    assert s.group_of == {"metaworld-drawer-close": "easy", "adroit-door": "door"}


def test_unknown_suite_names_the_available_ones():
    with pytest.raises(UserError, match=r"unknown suite 'papr'; allowed: .*paper"):
        suites.load_suite("papr")


@pytest.mark.parametrize("text,message", [
    ("tasks: [metaworld-reach, metaworld-raech]\n", r"unknown task in suite bad.yaml 'metaworld-raech'"),
    ("groups: {easy: [metaworld-reach], hard: [metaworld-reach]}\n", "appears twice"),
    ("tasks: [metaworld-reach]\ngroups: {easy: [metaworld-reach]}\n", "exactly one of"),
    ("description: nothing\n", "exactly one of"),
    ("tasks: [metaworld-reach]\ntask: [adroit-door]\n", r"unknown key in suite .* 'task'"),
    ("tasks: metaworld-reach\n", "non-empty list"),
    ("groups: {easy: []}\n", "non-empty list"),
    ("tasks: [metaworld-reach\n", "malformed YAML"),
])
def test_bad_suite_files_fail_with_one_line(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match=message):
        suites.load_suite(str(path))


def test_a_suite_file_by_path(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("description: two\ngroups:\n  a: [metaworld-reach]\n  b: [adroit-pen]\n")
    s = suites.load_suite(str(path))
    assert s.name == "mine" and s.tasks == ["metaworld-reach", "adroit-pen"] and s.group_of["adroit-pen"] == "b"


def test_cli_lists_suites():
    from typer.testing import CliRunner

    from omp_bench.cli import app

    # no COLUMNS: under pytest-xdist the module's console was made at 80 columns, and a group list wrapped there
    result = CliRunner().invoke(app, ["list", "suites"])
    assert result.exit_code == 0, result.output
    for name in SHIPPED:
        assert name in result.output
    assert "adroit 3, easy 21, medium 4, hard 4, very-hard 5" in result.output


@pytest.mark.slow
def test_every_paper_task_builds_and_renders_a_cloud_inside_its_crop():
    """All 37 tasks: env, renderer, crop. Few points and no demos keep it to about a second a task."""
    empty = []
    for name in suites.load_suite("paper").tasks:
        env = tasks.make_env(name, EnvConfig(), n_points=32)
        try:
            pc = env.reset(seed=0)["point_cloud"]
            assert pc.shape == (32, 6), name
            real = np.any(pc[:, :3] != 0, axis=1)
            if not real.all():
                empty.append(name)
            assert env.crop.mask(pc[real, :3].astype(np.float64)).all(), name
        finally:
            env.close()
    assert not empty, f"fewer than 32 points inside the crop: {empty}"
