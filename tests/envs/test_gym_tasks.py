"""Task plugins (envs/gym_tasks.py): a gymnasium environment of the test suite's own (pointmass_task.py) is a task
like the built-in ones: resolved against the contract, its demos from an expert function or a zarr, trained,
evaluated, re-evaluated and tabled through the CLI."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from omp_bench.core.errors import UserError

HERE = Path(__file__).parent
TASK = "gym:pointmass_task:PointMass-v0"
EXPERT = "pointmass_task:expert"


def _env_with_plugin_path() -> dict:
    """The CLI's environment: the plugin module importable, as a user's installed package would be."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}


@pytest.mark.slow
def test_plugin_task_trains_evaluates_reevaluates_deploys_and_tables(cli, tmp_path, plugin_on_path):
    from omp_bench.core.config import resolve
    from omp_bench.data.demos import DemoSettings, ensure

    overrides = {"data": {"expert": EXPERT}, "env": {"episode_length": 30}}
    # the expert's demos made here, where torch is loaded already: the sweep finds them in the shared cache
    demos = ensure(DemoSettings.from_run(resolve("omp-dde", TASK, 0, "smoke", overrides)))
    env = _env_with_plugin_path()
    results = tmp_path / "results"
    ran = cli("run", "--tasks", TASK, "--methods", "omp-dde", "--seeds", "0", "--profile", "smoke",
              "--set", f"data.expert={EXPERT}", "--set", "env.episode_length=30", "--results", results,
              "--experiment", "plug", env=env, timeout=300)
    assert ran.returncode == 0, ran.stdout + ran.stderr
    assert sorted(demos.parent.glob(f"{TASK}-*.zarr")) == [demos]  # the same demo key in both: none made again
    run_dir = results / "plug" / "omp-dde" / TASK / "seed0"
    status = json.loads((run_dir / "status.json").read_text())
    assert status["state"] == "done"
    evals = [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in evals] == [0, 1, 2] and all(e["episodes"] == 2 for e in evals)

    reeval = cli("reeval", "--run", run_dir, "--episodes", "3", env=env, timeout=300)
    assert reeval.returncode == 0, reeval.stdout + reeval.stderr
    result = json.loads((run_dir / "reeval-best.json").read_text())
    assert result["episodes"] == 3 and len(result["seeds"]) == 3

    deployed = subprocess.run([sys.executable, str(HERE.parents[1] / "examples" / "deploy.py"), run_dir / "export",
                               "--steps", "12"], capture_output=True, text=True, env=env, timeout=300)
    assert deployed.returncode == 0, deployed.stderr
    summary = json.loads(deployed.stdout.splitlines()[-1])  # 12 steps of the plugin env, 3 actions a call
    assert (summary["steps"], summary["calls"]) == (12, 4)

    table = cli("table", "--results", results, env=env)
    assert table.returncode == 0, table.stderr
    header, _, row = table.stdout.splitlines()[:3]
    assert header.split(" | ")[-2] == TASK  # its own column, after the paper's and before their Average
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "OMP-DDE" and cells[-2].endswith("(n=1)") and cells[-1] == "-"
    source = f"Plugin tasks: {TASK} from pointmass_task (no installed package)."
    assert source in table.stdout and "Meta-World v3" not in table.stdout  # how the number was obtained
    assert json.loads((run_dir / "environment.json").read_text())["task_source"]["module"] == "pointmass_task"


def test_contract_is_checked_when_the_task_is_resolved(cli):
    out = cli("run", "--tasks", "gym:pointmass_task:WideAction-v0", "--methods", "omp-dde", "--seeds", "0",
              "--profile", "smoke", "--set", f"data.expert={EXPERT}", "--dry-run", env=_env_with_plugin_path())
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "bounded by [-2, 2], not [-1, 1]" in out.stderr


@pytest.fixture
def plugin_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE))


@pytest.mark.parametrize("name, message", [
    ("gym:pointmass_task:Nowhere-v0", "gymnasium has no environment 'Nowhere-v0' (after importing 'pointmass_task')"),
    ("gym:Nowhere-v0", "gymnasium has no environment 'Nowhere-v0' ("),  # then the entry points installed here
    ("gym:no_such_module_xyz:PointMass-v0", "cannot import module 'no_such_module_xyz'"),
    ("gym:", "expected gym:<env id> or gym:<module>:<env id>"),
])
def test_unresolvable_names_are_one_line(plugin_on_path, name, message):
    from omp_bench.envs import tasks

    with pytest.raises(UserError, match=re.escape(message)):
        tasks.get(name)


def test_spaces_that_break_the_contract_are_named():
    from gymnasium import spaces

    from omp_bench.envs.gym_tasks import contract_violation, observation_violation

    cloud = spaces.Box(-1, 1, (16, 6))
    state = spaces.Box(-1, 1, (3,))
    good = spaces.Dict({"point_cloud": cloud, "agent_pos": state})
    action = spaces.Box(-1, 1, (2,))
    assert contract_violation(good, action) is None
    assert "not a Dict" in contract_violation(cloud, action)
    assert "no agent_pos" in contract_violation(spaces.Dict({"point_cloud": cloud}), action)
    assert "(points, 6)" in contract_violation(spaces.Dict({"point_cloud": spaces.Box(-1, 1, (16, 3)),
                                                            "agent_pos": state}), action)
    assert "Box of shape (action dim,)" in contract_violation(good, spaces.Discrete(3))
    assert observation_violation({"point_cloud": np.zeros((16, 6)), "agent_pos": np.zeros(3)}, good, "reset") is None
    assert observation_violation({"point_cloud": np.zeros((15, 6)), "agent_pos": np.zeros(3)}, good, "step") == \
        "its step returns point_cloud of shape (15, 6); its space says (16, 6)"


def test_a_plugin_task_needs_a_source_of_demos(plugin_on_path):
    from omp_bench.core.config import resolve

    with pytest.raises(UserError, match="has no scripted expert: give its demos as --dataset"):
        resolve("omp-dde", TASK, 0, "smoke")
    with pytest.raises(UserError, match="module 'pointmass_task' has no 'nobody'"):
        resolve("omp-dde", TASK, 0, "smoke", {"data": {"expert": "pointmass_task:nobody"}})
    cfg = resolve("omp-dde", TASK, 0, "smoke", {"data": {"dataset": "robot.zarr"}})
    assert cfg.family == "gym" and cfg.env.episode_length == 100  # the smoke profile's
    cfg = resolve("omp-dde", TASK, 0, "paper", {"data": {"expert": EXPERT}})
    assert cfg.env.episode_length == 40 and cfg.data.points_stored == 32  # the environment's own
    with pytest.raises(UserError, match="is not a gym rule; allowed: any, end"):
        resolve("omp-dde", TASK, 0, "smoke", {"data": {"expert": EXPERT}, "env": {"success_rule": "reference"}})


def test_a_given_dataset_is_checked_against_the_task_sizes(plugin_on_path, tmp_path):
    from omp_bench.core import preflight
    from omp_bench.data.zarr_io import write_dataset

    rows = 6
    arrays = {"point_cloud": np.zeros((rows, 32, 6), np.float32), "state": np.zeros((rows, 2), np.float32),
              "action": np.zeros((rows, 4), np.float32)}
    write_dataset(tmp_path / "robot.zarr", arrays, np.array([rows]))
    with pytest.raises(UserError, match=f"4-D data/action, but task {TASK} takes 2-D actions"):
        preflight.dataset(tmp_path / "robot.zarr", task=TASK)
    arrays["action"] = np.zeros((rows, 2), np.float32)
    write_dataset(tmp_path / "fits.zarr", arrays, np.array([rows]))
    preflight.dataset(tmp_path / "fits.zarr", task=TASK)


def test_expert_demos_and_the_success_rule(plugin_on_path):
    from omp_bench.core.config import EnvConfig
    from omp_bench.data.demos import collect_episode, load_expert
    from omp_bench.envs import tasks

    env = tasks.make_env(TASK, EnvConfig(episode_length=40), n_points=48)
    try:
        episode = collect_episode(env, seed=3, min_success=1, expert=load_expert(EXPERT, env.action_dim))
        assert episode["point_cloud"].shape == (40, 48, 6) and episode["action"].shape == (40, 2)
        clouds = episode["point_cloud"]  # the env's 32 points in FPS order, then repeated from the first
        assert np.array_equal(clouds[:, 32:], clouds[:, :16]) and len(np.unique(clouds[0], axis=0)) == 32
        assert env.episode_success([True, False]) == 1.0 and env.spec.name == TASK
        env.success_rule = "end"
        assert env.episode_success([True, False]) == 0.0
        with pytest.raises(UserError, match=r"returned an action of shape \(3,\); the task takes finite actions "
                                            r"of shape \(2,\)"):
            load_expert("pointmass_task:three_d_expert", 2)(env.reset(0))
    finally:
        env.close()


def test_a_resampled_cloud_keeps_the_encoders_feature():
    """Whatever point counts a profile sets, the max-pooled PointNet feature of a plugin task's cloud is the same."""
    import torch

    from omp_bench.envs.gym_tasks import resample
    from omp_bench.model.pointnet import PointNet

    cloud = np.random.default_rng(0).uniform(1, 2, (32, 6)).astype(np.float32)  # a scene away from the origin
    torch.manual_seed(0)
    encoder = PointNet(3, (16, 32), 8).eval()

    def feature(points: np.ndarray) -> torch.Tensor:
        with torch.no_grad():
            return encoder(torch.from_numpy(points[None, :, :3]))

    features = [feature(resample(cloud, n)) for n in (32, 48, 128)]
    assert all(torch.allclose(f, features[0], rtol=0, atol=1e-6) for f in features)
    zero_rows = np.vstack([cloud, np.zeros((16, 6), np.float32)])  # what the built-in tasks' padding would give
    assert not torch.allclose(feature(zero_rows), features[0], rtol=0, atol=1e-3)
    assert np.array_equal(resample(cloud, 8), resample(cloud, 32)[:8])  # a prefix is itself an FPS


def test_an_early_termination_holds_its_last_step_to_the_end(plugin_on_path):
    from omp_bench.core.config import EnvConfig
    from omp_bench.data.demos import load_expert
    from omp_bench.envs import tasks

    env = tasks.make_env("gym:pointmass_task:StopAtGoal-v0", EnvConfig(episode_length=60, success_rule="end"),
                         n_points=32)
    try:
        expert, obs, steps = load_expert(EXPERT, 2), env.reset(1), []
        for _ in range(env.episode_length):
            steps.append(env.step(expert(obs)))
            obs = steps[-1].obs
        first = next(i for i, s in enumerate(steps) if s.success)
        assert first < 50 and all(s.success and s.reward == 0.0 for s in steps[first + 1:])
        assert all(np.array_equal(s.obs["point_cloud"], steps[first].obs["point_cloud"]) for s in steps[first:])
        assert env.episode_success([s.success for s in steps]) == 1.0
    finally:
        env.close()


def test_an_entry_point_registers_the_environment(tmp_path, monkeypatch):
    """`gym:<env id>` alone: the env id comes from a module the `omp_bench.tasks` entry-point group names."""
    from omp_bench.envs import gym_tasks, tasks

    (tmp_path / "ep_pointmass.py").write_text(
        "import gymnasium\nfrom pointmass_task import PointMassEnv\n"
        "gymnasium.register('EntryPointMass-v0', entry_point=PointMassEnv, max_episode_steps=25)\n")
    dist = tmp_path / "ep_pointmass-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-pointmass\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[omp_bench.tasks]\npointmass = ep_pointmass\n")
    monkeypatch.syspath_prepend(str(HERE))
    monkeypatch.syspath_prepend(str(tmp_path))
    import pointmass_task  # noqa: F401  (its own ids registered already: the entry point adds one)

    assert gym_tasks.entry_point_tasks() == {"gym:EntryPointMass-v0": "pointmass"}  # `omp-bench list tasks` rows
    spec = tasks.get("gym:EntryPointMass-v0")
    assert (spec.episode_length, spec.points_stored, tasks.dims(spec.name)) == (25, 32, (2, 2))


def test_the_source_of_a_task_names_its_distribution():
    from omp_bench.envs import gym_tasks

    from importlib.metadata import version

    assert gym_tasks.source("gym:CartPole-v1") == {"task": "gym:CartPole-v1", "module":
                                                   "gymnasium.envs.classic_control.cartpole",
                                                   "distribution": "gymnasium", "version": version("gymnasium")}


def test_a_namespaced_env_id_round_trips_through_its_run_folder():
    from omp_bench.core.rundir import RunKey

    key = RunKey("omp-dde", "", "gym:mylab.envs:mylab/Reach-v1", 10)
    assert "/" not in key.parts[1] and RunKey.parse(key.rel) == key
    labelled = RunKey("omp-dde", "", "arm+gripper", 0)  # a dataset's label (docs/data.md) keeps its "+"
    assert RunKey.parse(labelled.rel) == labelled


def test_the_gymnasium_face_and_the_picture_of_a_plugin_task(plugin_on_path, tmp_path):
    """What AsyncVectorEnv workers build (gymnasium_env.make) holds its observations in its spaces; `show` draws it."""
    from omp_bench.envs import gymnasium_env
    from omp_bench.tools.show import show

    env = gymnasium_env.make(TASK, points=48, episode_length=5)
    try:
        obs, _ = env.reset(seed=2)
        assert env.observation_space.contains(obs) and env.action_space.shape == (2,)
        for _ in range(5):
            obs, _, _, truncated, info = env.step(env.action_space.sample())
        assert truncated and "episode_success" in info and env.observation_space.contains(obs)
    finally:
        env.close()
    assert show(TASK, tmp_path / "pc.png", points=48).stat().st_size > 0


def test_demos_of_the_scripted_experts_keep_their_cache_key():
    """data.expert joined the demo settings after datasets were cached: at None it leaves the key as it was."""
    import hashlib

    from omp_bench.data.demos import DemoSettings

    scripted = DemoSettings(task="metaworld-reach")
    before = {k: v for k, v in scripted.__dict__.items() if k != "expert"}  # the settings as they were
    assert scripted.key() == hashlib.sha256(json.dumps(before, sort_keys=True).encode()).hexdigest()[:10]
    assert DemoSettings(task="metaworld-reach", expert="mylab.experts:reach").key() != scripted.key()


def test_plugin_task_demos_on_two_workers_are_the_serial_build(plugin_on_path, tmp_path):
    """The spawned demo workers import the plugin's module and expert as this process does (its sys.path)."""
    from omp_bench.data.demos import DemoSettings, generate
    from omp_bench.data.zarr_io import content_hash

    settings = DemoSettings(task=TASK, episodes=3, points=48, episode_length=40, expert=EXPERT)
    serial = generate(settings, tmp_path / "serial.zarr", workers=1)
    parallel = generate(settings, tmp_path / "parallel.zarr", workers=2)
    assert content_hash(tmp_path / "serial.zarr") == content_hash(tmp_path / "parallel.zarr")
    assert serial["episode_seeds"] == parallel["episode_seeds"] and len(serial["episode_seeds"]) == 3


# A sweep's parent, started in `cwd`, resolves the task as planning does (sweep/sweeper._template), then starts a
# worker in another folder with only what Ray sends a cluster's workers (executors.RUN_ENV): the least a worker gets.
PARENT = """
import os, subprocess, sys
{prelude}
from omp_bench.envs import tasks
from omp_bench.sweep.executors import RUN_ENV
tasks.get("gym:cwd_pointmass:PointMass-v0")
env = {{"PATH": os.environ["PATH"], **{{k: os.environ[k] for k in RUN_ENV if k in os.environ}}}}
worker = "from omp_bench.envs import tasks; print(tasks.get('gym:cwd_pointmass:PointMass-v0').points_stored)"
sys.exit(subprocess.run([sys.executable, "-c", worker], cwd=sys.argv[1], env=env).returncode)
"""


@pytest.mark.parametrize("prelude", ["", "sys.path.insert(0, os.getcwd())"], ids=["console script", "python -m"])
def test_a_task_module_found_only_in_the_working_directory_reaches_a_worker_started_elsewhere(tmp_path, prelude):
    """The console script's sys.path lacks the working directory (omp-bench adds it); `python -m omp_bench.cli`
    puts it first, where the module was found without omp-bench passing the folder on in PYTHONPATH: a Ray
    cluster's worker, started in a folder of its own, could not import it."""
    cwd, elsewhere = tmp_path / "cwd", tmp_path / "elsewhere"
    cwd.mkdir(), elsewhere.mkdir()
    (cwd / "cwd_pointmass.py").write_text((HERE / "pointmass_task.py").read_text())
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-P", "-c", PARENT.format(prelude=prelude), str(elsewhere)], cwd=cwd,
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.split() == ["32"], res.stdout + res.stderr
