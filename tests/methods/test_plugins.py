"""Method plugins: an Objective from outside omp-bench (tests/methods/plugin/omp_toy_flow.py), named as
module:Class or declared through a `.dist-info` entry point as an installed distribution declares one, is planned,
trained, tabled and re-evaluated like a built-in method; one that breaks the objective contract is refused in one
line before any run starts."""
import json
import os
import sys
from pathlib import Path

import pytest

from omp_bench.core import config, rundir
from omp_bench.core.errors import UserError
from omp_bench.methods import contract, plugins, registry

PLUGIN_DIR = Path(__file__).parent / "plugin"


def declare(site: Path, entries: dict[str, str], name: str = "omp-bench-toy", version: str = "0.1") -> Path:
    """A site folder holding one distribution's `.dist-info` with these `omp_bench.methods` entry points (what pip
    writes when it installs a package whose pyproject declares them)."""
    dist = site / f"{name.replace('-', '_')}-{version}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (dist / "entry_points.txt").write_text(f"[{plugins.GROUP}]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items()))
    return site


@pytest.fixture
def installed(monkeypatch, tmp_path):
    """The toy plugin importable and declared as `toy-flow` by the distribution omp-bench-toy 0.1."""
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    site = declare(tmp_path / "site", {"toy-flow": "omp_toy_flow:ToyFlow"})
    monkeypatch.syspath_prepend(str(site))
    registry.refresh()
    yield site
    registry.refresh()


def test_an_entry_point_method_is_listed_resolved_and_has_its_own_config(installed):
    assert registry.names()[-1] == "toy-flow" and "toy-flow" not in registry.REGISTRY
    spec = registry.get("toy-flow")
    assert (spec.objective, spec.origin, spec.nfe, spec.uses_r) == (
        "omp_toy_flow:ToyFlow", "entry point of omp-bench-toy 0.1", 2, False)
    assert spec.description.startswith("Flow matching (rectified flow)")
    cfg = config.resolve("toy-flow", "metaworld-reach", 0, "smoke", {"objective": {"sample_steps": 3}})
    assert cfg.method == "toy-flow" and cfg.objective == {"sample_steps": 3}
    by_path = config.resolve("omp_toy_flow:ToyFlow", "metaworld-reach", 0, "smoke", {"objective": {"sample_steps": 3}})
    assert registry.get("omp_toy_flow:ToyFlow").origin == "module path"
    # one objective under two names is two methods: two hashes, neither a built-in's
    hashes = {cfg.config_hash(), by_path.config_hash(), config.resolve("omp-dde", "metaworld-reach", 0, "smoke")
              .config_hash()}
    assert len(hashes) == 3
    with pytest.raises(UserError, match="unknown ToyFlow objective setting 'objective.steps'; allowed: sample_steps"):
        config.resolve("toy-flow", "metaworld-reach", 0, "smoke", {"objective": {"steps": 3}})
    with pytest.raises(UserError, match=r"objective.sample_steps"):
        config.resolve("toy-flow", "metaworld-reach", 0, "smoke", {"objective": {"sample_steps": 0}})


def test_list_methods_says_where_each_comes_from_and_config_shows_a_plugins_settings(installed):
    from typer.testing import CliRunner

    from omp_bench.cli import app

    listed = CliRunner().invoke(app, ["list", "methods"], terminal_width=200)
    assert listed.exit_code == 0, listed.output
    rows = {line.split("│")[1].strip(): line for line in listed.output.splitlines() if line.count("│") >= 4}
    assert "built in" in rows["omp-dde"] and "│ 1 " in rows["omp-dde"]
    assert "entry point of omp-bench-toy 0.1 (omp_toy_flow:ToyFlow)" in rows["toy-flow"]
    assert "│ 2 " in rows["toy-flow"]
    shown = CliRunner().invoke(app, ["config", "--method", "omp_toy_flow:ToyFlow", "--task",
                                        "metaworld-reach", "--set", "objective.sample_steps=5"])
    assert shown.exit_code == 0, shown.output
    cfg = config.resolve("omp_toy_flow:ToyFlow", "metaworld-reach", 0, "paper", {"objective": {"sample_steps": 5}})
    assert "method: omp_toy_flow:ToyFlow" in shown.stdout and "objective:\n  sample_steps: 5" in shown.stdout
    assert shown.stderr.strip() == f"config hash {cfg.config_hash()}"


@pytest.mark.parametrize("method, says", [
    ("omp_toy_flow:NoNfe", "does not implement nfe (an Objective needs nfe, loss and sample)"),
    ("omp_toy_flow:WrongShape", "sample must return a tensor of the noise's shape (4, 4, 3), not shape (4, 1, 3)"),
    ("omp_toy_flow:VectorLoss", "loss must be a 0-dim tensor (a scalar), not a tensor of shape (4,)"),
    ("omp_toy_flow:NanLoss", "loss is not finite (nan) on a random batch"),
    ("omp_toy_flow:WrongNfe", "sample called the network 2 times where nfe says 1"),
    ("omp_toy_flow:NoDefault", "its Settings do not build from their defaults: TypeError: "),
    ("omp_toy_flow:NotAnObjective", "is not a subclass of omp_bench.methods.objective.Objective"),
    ("omp_toy_flow:Missing", "module 'omp_toy_flow' has no 'Missing'"),
    ("omp_no_such_plugin:Flow", "cannot import module 'omp_no_such_plugin': no module named 'omp_no_such_plugin'"),
    ("omp_toy_flow.sub:Flow", "cannot import module 'omp_toy_flow.sub': no module named 'omp_toy_flow.sub'"),
    ("omp_toy_flow:", "'omp_toy_flow:' is not module:Class"),
    ("omp_toy_flow:ToyFlow.Settings", "'omp_toy_flow:ToyFlow.Settings' is not module:Class"),
    ("omp_toy_flow", "unknown method 'omp_toy_flow'; allowed: dp3, flowpolicy, mp1, omp-dde, omp-jvp, simple-dp3, "
                     "toy-flow, or module:Class"),
])
def test_an_objective_that_breaks_the_contract_is_refused_in_one_line(installed, method, says):
    with pytest.raises(UserError) as refused:
        registry.get(method)
    message = str(refused.value)
    assert says in message and "\n" not in message, message
    assert method not in registry._PLUGINS


def test_the_contract_accepts_every_built_in_objective_and_leaves_the_random_streams_alone(monkeypatch):
    """The check runs in the process that trains (a worker resolves its method): the CPU's stream is restored,
    and a GPU's is never reseeded (fork_rng(devices=[]) would not restore it)."""
    import torch

    reseeded = []
    monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda seed: reseeded.append(seed))
    torch.manual_seed(123)
    reseeded.clear()
    state = torch.get_rng_state()
    for name, spec in registry.REGISTRY.items():
        contract.check(name, spec.objective, spec.origin, spec.objective_class())
    assert torch.equal(torch.get_rng_state(), state) and reseeded == []


def test_entry_points_that_cannot_be_used_are_listed_with_why(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    site = declare(tmp_path / "a", {"omp-dde": "omp_toy_flow:ToyFlow", "nan-flow": "omp_toy_flow:NanLoss",
                                    "twice": "omp_toy_flow:ToyFlow"})
    declare(tmp_path / "a", {"twice": "omp_toy_flow:WrongNfe"}, name="other-lab", version="2.0")
    monkeypatch.syspath_prepend(str(site))
    registry.refresh()
    try:
        rows = {(name, origin.split(" (")[0]): spec for name, spec, origin in registry.listing()}
        assert registry.get("omp-dde") is registry.REGISTRY["omp-dde"]  # a built-in's name stays the built-in's
        assert ("omp-dde", "entry point of omp-bench-toy 0.1") in rows and registry.names().count("omp-dde") == 1
        why = {name: origin for name, spec, origin in registry.listing() if spec is None}
        assert "not used, a built-in method has this name" in why["omp-dde"]
        assert "loss is not finite" in why["nan-flow"]
        assert "declared by more than one entry point" in why["twice"] and "other-lab 2.0" in why["twice"]
    finally:
        registry.refresh()


CHANGING_PLUGIN = """from pydantic.dataclasses import dataclass
from omp_toy_flow import ToyFlow

@dataclass
class Settings:
    sample_steps: int = {steps}

class Flow(ToyFlow):
    Settings = Settings
"""


def test_a_plugins_changed_defaults_reach_the_next_plan(monkeypatch, tmp_path):
    """The sweep keeps resolved configs on disk keyed by omp-bench's own code, which a plugin's is not: a default
    changed in the plugin must be planned, not an earlier plan's memo."""
    from omp_bench.sweep import sweeper

    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = sweeper.SweepSpec(methods=["omp_changing_flow:Flow"], seeds=[0], tasks=["metaworld-reach"],
                             profile="smoke", results=tmp_path / "runs")
    planned = []
    for steps in (2, 3):
        (tmp_path / "omp_changing_flow.py").write_text(CHANGING_PLUGIN.format(steps=steps))
        sys.modules.pop("omp_changing_flow", None)
        registry.refresh()
        sweeper._TEMPLATES.clear()  # what a fresh process starts with
        planned.append(sweeper.plan(spec)[0].template.objective["sample_steps"])
    registry.refresh()
    assert planned == [2, 3]


def test_a_refused_plugin_stops_the_sweep_before_anything_is_written(cli, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(PLUGIN_DIR)}
    res = cli("run", "--tasks", "metaworld-reach", "--methods", "omp-dde,omp_toy_flow:WrongShape", "--seeds", "0",
              "--profile", "smoke", "--results", tmp_path / "runs", env=env)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "omp_toy_flow:WrongShape" in lines[0] and "noise's shape" in lines[0], res.stderr
    assert not (tmp_path / "runs").exists()


def omp_bench_script() -> str:
    """The console script a user types (not `python -m`, which would put the working directory on sys.path)."""
    return str(Path(sys.executable).parent / "omp-bench")


@pytest.mark.slow
def test_plugins_run_a_smoke_sweep_beside_omp_dde_and_get_their_own_rows(tmp_path, smoke_dataset):
    """A sweep of omp-dde, the entry point's toy-flow and the module path omp_toy_flow:ToyFlow, from the plugin's
    folder as the working directory (the console script does not put it on sys.path: omp-bench does, and its
    workers inherit it); then `table --stats` and `reeval` from elsewhere, `reeval` reading the method from the run
    folder's config."""
    import subprocess

    site = declare(tmp_path / "site", {"toy-flow": "omp_toy_flow:ToyFlow"})
    env = {**os.environ, "PYTHONPATH": str(site)}
    results = tmp_path / "runs"

    def omp_bench(*args, cwd=None):
        res = subprocess.run([omp_bench_script(), *map(str, args)], capture_output=True, text=True, env=env,
                             cwd=cwd, timeout=300)
        assert res.returncode == 0, res.stdout + res.stderr
        return " ".join(res.stdout.split())

    methods = ["omp-dde", "toy-flow", "omp_toy_flow:ToyFlow"]
    said = omp_bench("run", "--tasks", "metaworld-drawer-close", "--methods", ",".join(methods), "--seeds", "0",
                     "--profile", "smoke", "--set", "train.epochs=1", "--set", "eval.episodes=1",
                     # the smoke demos as a given dataset: evaluation episodes can then be short (the demos'
                     # episode length is that of the expert's runs)
                     "--set", f"data.dataset={smoke_dataset}", "--set", "env.episode_length=10",
                     "--workers", "2", "--results", results,
                     "--experiment", "plugins", cwd=PLUGIN_DIR)
    assert "3 done, 0 failed" in said, said
    exp = results / "plugins"
    for method in methods:
        run_dir = exp / method / "metaworld-drawer-close" / "seed0"
        assert rundir.read_status(run_dir)["state"] == "done"
        assert rundir.read_config_dict(run_dir)["method"] == method
    environment = json.loads(rundir.environment_file(exp / "toy-flow/metaworld-drawer-close/seed0").read_text())
    assert environment["method"]["origin"] == "entry point of omp-bench-toy 0.1"
    assert environment["method"]["file"] == str(PLUGIN_DIR / "omp_toy_flow.py")
    assert rundir.read_status(exp / "toy-flow/metaworld-drawer-close/seed0")["nfe"] == 2

    env["PYTHONPATH"] = os.pathsep.join([str(site), str(PLUGIN_DIR)])  # elsewhere: the plugin is installed
    table = omp_bench("table", "--results", results, "--experiment", "plugins", "--stats", "--reps", "100",
                      "--score", "last")
    for label in ("OMP-DDE", "toy-flow", "omp_toy_flow:ToyFlow"):
        assert table.count(f"| {label} |") >= 2, table  # the main table's row and the statistics' row
    reeval = omp_bench("reeval", "--run", exp / "omp_toy_flow:ToyFlow/metaworld-drawer-close/seed0",
                       "--episodes", "1", "--checkpoint", "last")
    assert "success" in reeval and "1 fresh episodes" in reeval
