"""omp_bench's exact FPS (envs/fps.py) returns fpsample.fps_sampling's indices, in order, on the clouds the
environments render and on clouds full of ties."""
import fpsample
import numpy as np
import pytest

from omp_bench.envs import fps, pointcloud


def reference(xyz: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    return fpsample.fps_sampling(np.ascontiguousarray(xyz, dtype=np.float32), n, start_idx=start).astype(np.int64)


def test_a_grid_full_of_equal_distances_gets_the_references_choices_among_ties():
    """An integer grid, every point repeated: at every pick many points are equally far (exact float ties), and
    fpsample takes the last of them. A sampler taking the first (np.argmax's rule) differs within a few picks."""
    grid = np.stack(np.meshgrid(*(np.arange(6.0),) * 3), axis=-1).reshape(-1, 3)
    cloud = np.concatenate([grid, grid[::-1]])  # 432 points, each twice
    for start in (0, 7, 431):
        assert np.array_equal(fps.farthest_point_indices(cloud, 200, start), reference(cloud, 200, start))


@pytest.mark.parametrize("points", [300, 4000])
def test_random_clouds_of_float32_coordinates(points):
    rng = np.random.default_rng(points)
    for scale in (1e-3, 1.0, 50.0):
        cloud = (rng.normal(size=(points, 3)) * scale).astype(np.float32)
        assert np.array_equal(fps.farthest_point_indices(cloud, 256), reference(cloud, 256))
    every = fps.farthest_point_indices(cloud[:300], 300)  # all of them, in FPS order
    assert sorted(every) == list(range(300)) and np.array_equal(every, reference(cloud[:300], 300))


@pytest.mark.parametrize("task", ["metaworld-drawer-close", "adroit-door"])
def test_the_clouds_an_environment_renders(task, monkeypatch):
    """The cropped clouds of a reset and a few steps, as the evaluator samples them."""
    from omp_bench.core.config import resolve
    from omp_bench.envs import tasks

    clouds = []

    def keep(xyz, n, start=0):
        clouds.append((np.array(xyz, dtype=np.float32), n))
        return fps.farthest_point_indices(xyz, n, start)

    monkeypatch.setattr(pointcloud, "farthest_point_indices", keep)
    cfg = resolve("omp-dde", task, 0, profile="quick")
    env = tasks.make_env(task, cfg.env, n_points=256, horizon=cfg.horizon)
    try:
        env.reset(3)
        rng = np.random.default_rng(0)
        for _ in range(3):
            env.step(rng.uniform(-1, 1, env.action_dim), observe=True)
    finally:
        env.close()
    assert len(clouds) >= 4 and all(len(x) > n for x, n in clouds)
    for x, n in clouds:
        assert np.array_equal(fps.farthest_point_indices(x, n), reference(x, n))


@pytest.mark.parametrize("shape, n, start", [((10, 2), 3, 0), ((10, 3), 11, 0), ((10, 3), 0, 0), ((10, 3), 3, 10)])
def test_what_it_cannot_sample_is_named(shape, n, start):
    with pytest.raises(ValueError, match="farthest point sampling"):
        fps.farthest_point_indices(np.zeros(shape), n, start)
