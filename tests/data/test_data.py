import numpy as np
import pytest
import torch
import zarr

from omp_bench.data.replay import SequenceDataset, window_index
from omp_bench.data.zarr_io import read_dataset, write_dataset
from omp_bench.core.errors import UserError
from omp_bench.model.normalizer import LimitsNormalizer


def test_normalizer_round_trips_and_maps_to_unit_box():
    x = torch.randn(500, 5) * torch.tensor([1.0, 10.0, 0.1, 3.0, 0.0]) + 2.0  # last dimension constant
    n = LimitsNormalizer(5).fit(x)
    y = n.normalize(x)
    assert torch.allclose(y[:, :4].min(0).values, torch.full((4,), -1.0), atol=1e-5)
    assert torch.allclose(y[:, :4].max(0).values, torch.full((4,), 1.0), atol=1e-5)
    assert torch.allclose(y[:, 4], torch.zeros(500))  # constant dimension -> midpoint
    torch.testing.assert_close(n.unnormalize(y), x, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_dataset_has_the_reference_layout(smoke_dataset):
    root = zarr.open_group(str(smoke_dataset), mode="r")
    assert root.metadata.zarr_format == 2  # DP3/FlowPolicy/MP1 read it with zarr 2.12
    assert set(root["data"].array_keys()) == {"point_cloud", "state", "action", "img", "depth", "full_state"}
    assert set(root["meta"].array_keys()) == {"episode_ends"}
    d = root["data"]
    expected = {"point_cloud": np.float32, "state": np.float32, "action": np.float32, "img": np.uint8,
                "depth": np.float32, "full_state": np.float32}
    for key, dtype in expected.items():
        assert d[key].dtype == dtype, key
        assert d[key].chunks[0] == 100 and d[key].chunks[1:] == d[key].shape[1:], key
        comp = d[key].compressors[0]
        assert (comp.cname, comp.clevel, comp.shuffle) == ("zstd", 3, 1)
    n = d["action"].shape[0]
    assert d["point_cloud"].shape[1:] == (256, 6) and d["img"].shape[1:] == (128, 128, 3)
    ends = root["meta"]["episode_ends"][...]
    assert ends.dtype == np.int64 and ends[-1] == n and np.all(np.diff(ends) > 0)
    assert list(ends) == [100, 200]  # cumulative end indices of two 100-step episodes


def test_window_index_pads_with_edge_steps():
    idx = window_index(np.array([3, 5]), horizon=4, pad_before=1, pad_after=2)
    # episode 0 = rows 0..2; windows start at -1 .. 3-4+2=1
    assert idx[:3].tolist() == [[0, 0, 1, 2], [0, 1, 2, 2], [1, 2, 2, 2]]
    assert all(r.min() >= 3 for r in idx[3:])  # never crosses into the other episode


def test_sequence_dataset_batches(tmp_path):
    n = 30
    arrays = {"point_cloud": np.random.rand(n, 16, 6).astype(np.float32),
              "state": np.arange(n, dtype=np.float32)[:, None].repeat(3, 1),
              "action": np.arange(n, dtype=np.float32)[:, None].repeat(2, 1)}
    write_dataset(tmp_path / "d.zarr", arrays, np.array([10, 30]))
    ds = SequenceDataset(tmp_path / "d.zarr", horizon=4, n_obs_steps=2, n_action_steps=3, points=8)
    b = ds.batch(torch.tensor([0, 5]))
    assert b["obs"]["point_cloud"].shape == (2, 2, 8, 3)
    assert b["action"].shape == (2, 4, 2)
    # actions are consecutive rows, observations the first two of them
    a = b["action"][1, :, 0]
    assert torch.all(a[1:] - a[:-1] == 1)
    assert torch.equal(b["obs"]["agent_pos"][1, :, 0], a[:2])


def _thirty_windows(path) -> SequenceDataset:
    n = 30  # two episodes (10 and 20 steps); with the references' padding, one window per step: N = 30
    arrays = {"point_cloud": np.random.rand(n, 16, 6).astype(np.float32),
              "state": np.arange(n, dtype=np.float32)[:, None].repeat(3, 1),
              "action": np.arange(n, dtype=np.float32)[:, None].repeat(2, 1)}
    write_dataset(path, arrays, np.array([10, 30]))
    return SequenceDataset(path, horizon=4, n_obs_steps=2, n_action_steps=3)


@pytest.mark.parametrize("batch, kept, dropped", [(8, [8, 8, 8, 6], [8, 8, 8]), (7, [7, 7, 7, 7, 2], [7, 7, 7, 7]),
                                                  (29, [29, 1], [29]), (15, [15, 15], [15, 15]),
                                                  (64, [30], [30])])  # smaller than one batch: one batch both ways
def test_an_epoch_keeps_or_drops_its_partial_last_batch(tmp_path, batch, kept, dropped):
    """train.drop_last false (the references' DataLoader): ceil(N / batch) batches, the last one smaller; true
    (omp-bench before the setting): floor(N / batch), the same batches less the partial one."""
    ds = _thirty_windows(tmp_path / "d.zarr")
    assert len(ds) == 30
    epochs = {}
    for drop_last, sizes in ((False, kept), (True, dropped)):
        assert ds.batches_per_epoch(batch, drop_last) == len(sizes)
        batches = list(ds.epoch(batch, torch.Generator().manual_seed(0), drop_last=drop_last))
        assert [len(b["action"]) for b in batches] == sizes
        epochs[drop_last] = [b["action"][:, 0, 0] for b in batches]  # the first action's row: the window's identity
    assert sorted(torch.cat(epochs[False]).tolist()) == sorted(ds.action[ds.index[:, 0], 0].tolist())  # all, once
    assert all(torch.equal(a, b) for a, b in zip(epochs[True], epochs[False]))  # dropping changes nothing else
    steps = list(ds.epoch(batch, torch.Generator().manual_seed(0), steps=3, drop_last=False))
    assert [len(b["action"]) for b in steps] == [min(batch, 30)] * 3  # drawn with replacement: always full


def test_missing_and_corrupt_datasets_give_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="missing dataset"):
        read_dataset(tmp_path / "nope.zarr")
    (tmp_path / "bad.zarr").mkdir()
    (tmp_path / "bad.zarr" / "junk").write_text("x")
    with pytest.raises(UserError, match="corrupt dataset"):
        read_dataset(tmp_path / "bad.zarr")
    write_dataset(tmp_path / "short.zarr", {"point_cloud": np.zeros((5, 4, 6), np.float32),
                                           "state": np.zeros((5, 2), np.float32)}, np.array([5]))
    with pytest.raises(UserError, match="missing action"):
        read_dataset(tmp_path / "short.zarr")


def _arrays(rows=30, points=16):
    rng = np.random.default_rng(0)
    return {"point_cloud": rng.normal(size=(rows, points, 6)).astype(np.float32),
            "state": rng.normal(size=(rows, 4)).astype(np.float32),
            "action": rng.normal(size=(rows, 4)).astype(np.float32)}


def _nan_actions(a):
    a["action"][[3, 17]] = np.nan


def _inf_point(a):
    a["point_cloud"][5, 2, 1] = np.inf


def _four_channels(a):
    a["point_cloud"] = a["point_cloud"][..., :4]


def _state_rank_3(a):
    a["state"] = a["state"][..., None]


def _one_state_row_short(a):
    a["state"] = a["state"][:29]


@pytest.mark.parametrize("spoil, ends, message", [
    (_nan_actions, [10, 30], "data/action has NaN or inf in 2 of 30 rows (first: 3, 17)"),
    (_inf_point, [10, 30], "data/point_cloud has NaN or inf in 1 of 30 rows (first: 5)"),
    (_four_channels, [10, 30], "data/point_cloud has shape (30, 16, 4); expected (rows, points, 3 or 6)"),
    (_state_rank_3, [10, 30], "data/state has shape (30, 4, 1); expected (rows, state dim)"),
    (_one_state_row_short, [10, 30], "different row counts: data/point_cloud 30, data/state 29, data/action 30"),
    (None, [20, 10, 30], "meta/episode_ends must increase from above 0: episode_ends[1]=10 after 20"),
    (None, [0, 30], "meta/episode_ends must increase from above 0: episode_ends[0]=0 after 0"),
    (None, [10, 25], "meta/episode_ends ends at row 25, but the arrays have 30 rows"),
])
def test_a_dataset_is_validated_on_open_naming_the_array_and_the_rows(tmp_path, spoil, ends, message):
    arrays = _arrays()
    if spoil:
        spoil(arrays)
    write_dataset(tmp_path / "d.zarr", arrays, np.array(ends))
    with pytest.raises(UserError) as exc:
        read_dataset(tmp_path / "d.zarr")
    assert str(exc.value).startswith(f"corrupt dataset {tmp_path / 'd.zarr'}: ") and message in str(exc.value)
    assert len(str(exc.value).splitlines()) == 1


def test_train_points_beyond_a_given_datasets_clouds_are_refused_before_a_run_folder_is_made(tmp_path):
    from omp_bench.core import preflight
    from omp_bench.core.config import resolve

    write_dataset(tmp_path / "d.zarr", _arrays(points=16), np.array([10, 30]))
    cfg = resolve("mp1", "metaworld-reach", 0, "smoke", {"data": {"dataset": str(tmp_path / "d.zarr")}})
    with pytest.raises(UserError, match="train.train_points=128 must be <= the 16 points per cloud"):
        preflight.run_inputs(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_use_pc_color_trains_on_the_clouds_colours(smoke_dataset):
    """network.use_pc_color: the encoder reads xyz+rgb, so the training buffer keeps the colours (it kept xyz
    alone, and every such run died fitting its normalisers: 'size of tensor a (6) must match ... (3)')."""
    from omp_bench.core.config import resolve
    from omp_bench.model.policy import build_policy

    cfg = resolve("omp-dde", "metaworld-drawer-close", 0, "smoke", {"network": {"use_pc_color": True}})
    h = cfg.horizon
    ds = SequenceDataset(smoke_dataset, h.horizon, h.n_obs_steps, h.n_action_steps, points=cfg.train.train_points,
                         channels=cfg.network.pc_channels)
    assert ds.point_cloud.shape[-1] == 6 and ds.point_cloud[..., 3:].std() > 0  # the demos' real colours
    policy = build_policy(cfg, ds.action_dim, ds.state_dim, "cpu")
    policy.fit_normalizers(ds.action, ds.state, ds.point_cloud)
    loss, _ = policy.compute_loss(ds.batch(torch.arange(4)))
    loss.backward()
    first = policy.encoder.pointnet.mlp[0].weight  # the layer that reads the points: 6 input channels
    assert torch.isfinite(loss) and first.grad[:, 3:].abs().sum() > 0  # the colours reach the gradient
