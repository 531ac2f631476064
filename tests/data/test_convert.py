"""Plain numpy arrays -> a reference-layout dataset (omp_bench.data.convert), read back as training reads it."""
import numpy as np
import pytest

from omp_bench.core.errors import UserError
from omp_bench.data import convert
from omp_bench.data.zarr_io import read_dataset, sizes


def test_arrays_become_a_dataset_at_the_layouts_dtypes(tmp_path, robot_arrays):
    given = robot_arrays()
    img = np.random.default_rng(1).integers(0, 256, size=(34, 8, 8, 3))  # int64 values in 0..255
    found = convert.from_numpy(tmp_path / "robot.zarr", **given, img=img, depth=np.ones((34, 8, 8)))
    assert found == {"action": 7, "state": 5, "points": 128, "channels": 3, "rows": 34, "episodes": 2}
    arrays, ends = read_dataset(tmp_path / "robot.zarr", keys=("point_cloud", "state", "action", "img", "depth"))
    assert {k: a.dtype for k, a in arrays.items()} == {"point_cloud": np.float32, "state": np.float32,
                                                       "action": np.float32, "img": np.uint8, "depth": np.float32}
    assert ends.dtype == np.int64 and ends.tolist() == [20, 34]
    np.testing.assert_allclose(arrays["action"], given["action"].astype(np.float32))
    np.testing.assert_array_equal(arrays["img"], img)
    assert "7-D" in convert.describe(sizes(tmp_path / "robot.zarr"))


@pytest.mark.parametrize("change, message", [
    (lambda a: {**a, "state": a["state"][:-1]}, "different row counts"),
    (lambda a: {**a, "episode_ends": np.array([20, 30])}, "meta/episode_ends ends at row 30, but the arrays have 34"),
    (lambda a: {**a, "episode_ends": np.array([20.0, 34.0])}, "episode_ends holds float64 values"),
    (lambda a: {**a, "point_cloud": a["point_cloud"][..., :2]}, "expected (rows, points, 3 or 6)"),
    (lambda a: {**a, "action": a["action"][:, 0]}, "data/action has shape (34,)"),
    (lambda a: {**a, "img": np.full((34, 8, 8, 3), 0.5)}, "img must hold whole numbers in 0..255"),
    (lambda a: {**a, "action": np.where(np.arange(34)[:, None] == 3, np.nan, a["action"])},
     "data/action has NaN or inf in 1 of 34 rows (first: 3)"),
])
def test_bad_arrays_are_refused_in_one_line_and_nothing_is_written(tmp_path, robot_arrays, change, message):
    with pytest.raises(UserError, match=None) as err:
        convert.from_numpy(tmp_path / "robot.zarr", **change(robot_arrays()))
    assert message in str(err.value) and "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_path_is_never_overwritten(tmp_path, robot_arrays):
    convert.from_numpy(tmp_path / "robot.zarr", **robot_arrays())
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(UserError, match="exists; give a new path"):
        convert.from_numpy(tmp_path / "robot.zarr", **robot_arrays(action=2))
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert sizes(tmp_path / "robot.zarr")["action"] == 7


def test_a_conversion_done_meanwhile_to_the_same_path_is_kept(tmp_path, robot_arrays, monkeypatch):
    """Two conversions to one new path at once: the second to finish is refused in one line and the first's
    dataset kept. Before, both wrote into one fixed `.robot.zarr.tmp` (the second's start removed the first's
    arrays) and the one finishing last failed with a FileNotFoundError traceback."""
    from omp_bench.data import zarr_io

    write, out = zarr_io.write_dataset, tmp_path / "robot.zarr"

    def another_conversion_meanwhile(path, arrays, ends):
        write(path, arrays, ends)
        monkeypatch.setattr(zarr_io, "write_dataset", write)
        convert.from_numpy(out, **robot_arrays(action=2))  # starts after this one and ends before it

    monkeypatch.setattr(zarr_io, "write_dataset", another_conversion_meanwhile)
    with pytest.raises(UserError) as err:
        convert.from_numpy(out, **robot_arrays())
    assert str(err.value) == f"{out} was written by someone else meanwhile; it is kept, and this one is not " \
                             f"(give a new path)"
    assert sizes(out)["action"] == 2 and [p.name for p in tmp_path.iterdir()] == ["robot.zarr"]


def test_an_npz_names_its_arrays_as_the_layout_does(tmp_path, robot_arrays):
    np.savez(tmp_path / "ok.npz", **robot_arrays())
    assert convert.from_npz(tmp_path / "ok.npz", tmp_path / "ok.zarr")["episodes"] == 2
    np.savez(tmp_path / "extra.npz", **robot_arrays(), actions=np.zeros(3))
    with pytest.raises(UserError, match="unknown array 'actions'; allowed: point_cloud, state, action"):
        convert.from_npz(tmp_path / "extra.npz", tmp_path / "extra.zarr")
    np.savez(tmp_path / "short.npz", **{k: v for k, v in robot_arrays().items() if k != "episode_ends"})
    with pytest.raises(UserError, match="missing array 'episode_ends'"):
        convert.from_npz(tmp_path / "short.npz", tmp_path / "short.zarr")
