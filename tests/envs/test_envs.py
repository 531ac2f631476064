import numpy as np
import pytest

from omp_bench.core.config import EnvConfig
from omp_bench.envs.metaworld import REFERENCE_CROP, WORLD_CROP
from omp_bench.envs import tasks

pytestmark = pytest.mark.slow


def test_metaworld_point_cloud_size_crop_and_change():
    env = tasks.make_env("metaworld-drawer-close", EnvConfig(episode_length=50), n_points=512)
    try:
        obs = env.reset(seed=3)
        pc = obs["point_cloud"]
        assert pc.shape == (512, 6) and pc.dtype == np.float32
        assert obs["agent_pos"].shape == (9,)
        nonzero = np.any(pc[:, :3] != 0, axis=1)
        assert nonzero.all(), "the crop keeps more than 512 points: no zero padding expected"
        assert REFERENCE_CROP.mask(pc[:, :3].astype(np.float64)).all()
        for _ in range(15):  # the arm moves: the cloud must change
            step = env.step(env.expert_action())
        moved = step.obs["point_cloud"]
        assert np.abs(np.sort(moved[:, 2]) - np.sort(pc[:, 2])).max() > 0.01
        # another seed lays the scene out differently
        other = env.reset(seed=4)["point_cloud"]
        assert not np.allclose(np.sort(other[:, 0]), np.sort(pc[:, 0]))
        # the same seed reproduces the same observation
        again = env.reset(seed=3)["point_cloud"]
        np.testing.assert_array_equal(again, pc)
    finally:
        env.close()


def test_metaworld_world_frame_cloud_lies_above_the_table_inside_its_crop():
    env = tasks.make_env("metaworld-drawer-close", EnvConfig(episode_length=50, pc_frame="world"), n_points=256)
    try:
        pc = env.reset(seed=3)["point_cloud"][:, :3].astype(np.float64)
        assert WORLD_CROP.mask(pc).all() and (pc[:, 2] > 0).all()
        # The same depth image back-projected in the references' frame is the same scene up to a rigid motion:
        # pixel for pixel, the pairwise distances agree and a proper rotation (not a mirror) maps one onto the
        # other. Only to millimetres: the references' principal point is half a pixel off the image centre.
        from scipy.spatial.distance import pdist
        from scipy.spatial.transform import Rotation

        depth, _ = env.camera.render(env._env.data, rgb=False)
        world, ref = env.camera.world_points(depth, env._env.data), env.reference_points(depth)
        pixels = np.flatnonzero(WORLD_CROP.mask(world) & REFERENCE_CROP.mask(ref))
        pixels = pixels[:: max(1, len(pixels) // 300)]  # ~300 pixels of the scene both crops keep
        world, ref = world[pixels], ref[pixels]
        assert len(pixels) > 100 and np.abs(world - ref).max() > 0.1  # other coordinates ...
        assert np.abs(pdist(world) - pdist(ref)).max() < 0.01  # ... the same distances (scale, no shear)
        _, rssd = Rotation.align_vectors(world - world.mean(0), ref - ref.mean(0))
        assert rssd / np.sqrt(len(pixels)) < 0.005  # rms residual of the best rotation: a mirror image has none
        env.frame, env.crop = "reference", REFERENCE_CROP
        assert not np.allclose(env.observe()["point_cloud"][:, :3], pc)
    finally:
        env.close()
