"""The DAPG expert files: pinned checksums, the restricted unpickler, install, the search path, the report."""
import hashlib
import os
import pickle
import shutil

import numpy as np
import pytest

from omp_bench.envs import experts
from omp_bench.core.errors import UserError

# Observation and action sizes of AdroitHand{Hammer,Door,Pen}-v1
DIMS = {"hammer": (46, 26), "door": (39, 28), "pen": (45, 24)}


@pytest.fixture
def source(tmp_path):
    """A writable copy of the expert folder (the bundled one belongs to the package)."""
    src = tmp_path / "src"
    src.mkdir()
    for task in experts.TASKS:
        shutil.copyfile(experts.BUNDLED_DIR / experts.file_name(task), src / experts.file_name(task))
    return src


@pytest.mark.parametrize("task", experts.TASKS)
def test_expert_loads_with_the_documented_shapes(task):
    policy = experts.load_bytes(task, (experts.BUNDLED_DIR / experts.file_name(task)).read_bytes(), task)
    assert (policy.obs_dim, policy.action_dim) == DIMS[task]
    action = policy(np.zeros(policy.obs_dim))
    assert action.shape == (DIMS[task][1],) and action.dtype == np.float32 and np.isfinite(action).all()
    # the input normalisation is applied: a different observation moves the action
    assert not np.allclose(policy(np.ones(policy.obs_dim)), action)


def test_pinned_digests_match_the_bundled_sha256sums():
    listed = dict(reversed(line.split()) for line in (experts.BUNDLED_DIR / "SHA256SUMS").read_text().splitlines())
    assert {f"{t}-v0.pickle": d for t, d in experts.SHA256.items()} == listed


def test_install_copies_verified_files(source, tmp_path):
    dest = tmp_path / "cache"
    written = experts.install(source, dest=dest)
    assert sorted(p.name for p in written) == sorted(experts.file_name(t) for t in experts.TASKS)
    for p in written:
        assert hashlib.sha256(p.read_bytes()).hexdigest() == experts.SHA256[p.name.split("-")[0]]


def test_checksum_mismatch_is_refused_and_nothing_is_written(source, tmp_path):
    door = source / experts.file_name("door")
    data = bytearray(door.read_bytes())
    data[-10] ^= 0xFF  # one flipped byte inside the pickle
    door.write_bytes(bytes(data))
    dest = tmp_path / "cache"
    with pytest.raises(UserError, match="SHA-256"):
        experts.install(source, dest=dest)
    # hammer comes before door and is valid, but an install is all or nothing
    assert not dest.exists() or not any(dest.iterdir())


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_unexpected_class_is_refused_before_it_runs_and_nothing_is_written(source, tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    evil = pickle.dumps(_Evil(marker), protocol=3)
    (source / experts.file_name("door")).write_bytes(evil)
    # Pin the evil bytes so that the checksum passes: this exercises the second line of defence.
    monkeypatch.setitem(experts.SHA256, "door", hashlib.sha256(evil).hexdigest())
    dest = tmp_path / "cache"
    with pytest.raises(UserError, match=r"refused to unpickle (posix|os|nt)\.system"):
        experts.install(source, dest=dest)
    assert not marker.exists()
    assert not dest.exists() or not any(dest.iterdir())


def test_restricted_unpickler_refuses_other_globals_and_getattr_tricks():
    import collections

    with pytest.raises(UserError, match="collections.Counter"):
        experts.parse_policy(pickle.dumps(collections.Counter()), "test")
    with pytest.raises(UserError, match="builtins.object"):
        experts.parse_policy(b"\x80\x03cbuiltins\nobject\n.", "test")
    # builtins.getattr is allowed only to fetch the stored nonlinearity name from torch's function table
    for owner, attr in ((b"collections\nOrderedDict", b"fromkeys"), (b"torch._C\n_VariableFunctions", b"load")):
        payload = (b"\x80\x03cbuiltins\ngetattr\nc" + owner + b"\nX" + len(attr).to_bytes(4, "little") + attr
                   + b"\x86R.")
        with pytest.raises(UserError, match="refused to unpickle getattr"):
            experts.parse_policy(payload, "test")


def test_download_code_path_with_a_local_url(source, tmp_path):
    """The download path (urllib) is exercised with a file:// URL: no internet here."""
    dest = tmp_path / "cache"
    written = experts.install(None, url_template=f"file://{source}/{{file}}", dest=dest)
    assert len(written) == 3 and all(p.is_file() for p in written)
    with pytest.raises(UserError, match="cannot download"):
        experts.install(None, url_template=f"file://{tmp_path}/missing/{{file}}", dest=tmp_path / "other")
    assert not (tmp_path / "other").exists()


def test_search_path_order_and_a_clear_error(source, tmp_path, monkeypatch):
    monkeypatch.setenv(experts.ENV_VAR, str(source))
    assert experts.find("pen") == source / "pen-v0.pickle"
    monkeypatch.delenv(experts.ENV_VAR)
    monkeypatch.setenv("OMP_BENCH_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setattr(experts, "BUNDLED_DIR", tmp_path / "nowhere")
    with pytest.raises(UserError, match="experts install"):
        experts.find("door")
    experts.install(source, tasks=("door",))  # into the (empty) cache: found there next
    assert experts.find("door") == tmp_path / "empty-cache" / "experts" / "door-v0.pickle"


def test_a_fresh_clone_finds_the_bundled_experts(tmp_path, monkeypatch):
    """No environment variable, an empty cache: the copies inside the package are found, and they verify."""
    monkeypatch.delenv(experts.ENV_VAR, raising=False)
    monkeypatch.setenv("OMP_BENCH_CACHE", str(tmp_path / "empty-cache"))
    for task in experts.TASKS:
        path = experts.find(task)
        assert path.parent == experts.BUNDLED_DIR and path.is_relative_to(experts.Path(experts.__file__).parent)
        assert experts.load(task).obs_dim == DIMS[task][0]


def test_unknown_expert_task():
    with pytest.raises(UserError, match="relocate"):
        experts.file_name("relocate")


def test_cli_install_from_folder(source, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from omp_bench.cli import app

    monkeypatch.setenv("OMP_BENCH_CACHE", str(tmp_path / "cli-cache"))
    result = CliRunner().invoke(app, ["experts", "install", "--from", str(source)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "cli-cache" / "experts").iterdir()) == sorted(
        experts.file_name(t) for t in experts.TASKS)


@pytest.mark.slow
def test_report_measures_and_writes_between_markers(tmp_path):
    from omp_bench.tools import expert_report

    row = expert_report.measure("adroit-door", episodes=1)
    assert row.success_rate == 1.0 and row.accepted == 1 and row.mean_success_steps >= 10
    doc = tmp_path / "experts.md"
    doc.write_text(f"# Title\n\nbefore\n\n{expert_report.BEGIN}\nold table\n{expert_report.END}\n\nafter\n")
    expert_report.write_report([row], doc, "a note")
    text = doc.read_text()
    assert "old table" not in text and "before" in text and "after" in text and "a note" in text
    assert "| adroit-door | 1 | 100% | 100% |" in text


@pytest.mark.slow
def test_metaworld_experts_roll_out_unrendered_as_rendered_and_the_table_has_the_v2_floor():
    """`experts report` steps Meta-World's experts without a camera: the same hand path and success flags, seed for
    seed, as the rendering env the demos use; its table puts Meta-World's v2 CI floor beside each v3 rate."""
    from omp_bench.envs.metaworld import MetaWorldEnv
    from omp_bench.tools import expert_report

    paths = []
    for render in (True, False):
        env = MetaWorldEnv("reach", n_points=64, episode_length=60, render=render)
        try:
            obs = [env.reset(3)]
            obs += [env.step(env.expert_action()) for _ in range(60)]
        finally:
            env.close()
        assert ("point_cloud" in obs[0]) == render
        paths.append((np.stack([obs[0]["agent_pos"]] + [s.obs["agent_pos"] for s in obs[1:]]),
                      [s.success for s in obs[1:]]))
    (hand, flags), (hand_unrendered, flags_unrendered) = paths
    assert np.array_equal(hand, hand_unrendered) and flags == flags_unrendered and any(flags)
    assert np.abs(hand[-1] - hand[0]).max() > 0.01  # the expert moved the hand
    row = expert_report.measure("metaworld-reach", episodes=1, seed=3, episode_length=60)
    assert row.success_rate == 1.0 and row.mean_success_steps == sum(flags)
    assert expert_report.markdown_table([row]).splitlines()[-1].endswith("| 99% |")  # reach-v2's floor
