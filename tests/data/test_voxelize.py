from __future__ import annotations

import numpy as np
import torch
from spconv.pytorch.utils import PointToVoxel

from conquer.config import VoxelConfig
from conquer.data.voxelize import voxelize


def _points(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-12, 12, (n, 5)).astype(np.float32)
    pts[:, 2] = rng.uniform(-3, 5, n)
    # Crowd some voxels so max_points_per_voxel matters.
    pts[: n // 4, :3] = np.round(pts[: n // 4, :3])
    return pts


def test_matches_spconv_point_to_voxel():
    cfg = VoxelConfig(
        point_cloud_range=(-10, -10, -2, 10, 10, 4), voxel_size=(0.5, 0.5, 0.5), max_points_per_voxel=3,
        intensity_transform="none",
    )
    pts = _points()
    ours = voxelize(pts, cfg)
    gen = PointToVoxel(
        vsize_xyz=list(cfg.voxel_size), coors_range_xyz=list(cfg.point_cloud_range), num_point_features=5,
        max_num_voxels=100000, max_num_points_per_voxel=3,
    )
    vox, coords, num = gen(torch.from_numpy(pts))
    mean = (vox.sum(1) / num[:, None]).numpy()
    order = np.lexsort(coords.numpy().T[::-1])
    assert len(ours) == len(coords)
    np.testing.assert_array_equal(ours.coords, coords.numpy()[order])
    np.testing.assert_array_equal(ours.num_points, num.numpy()[order])
    np.testing.assert_allclose(ours.features, mean[order], atol=1e-5)
    assert ours.num_points.max() == 3


def test_range_dropping_and_tanh():
    cfg = VoxelConfig(point_cloud_range=(0, 0, 0, 2, 2, 2), voxel_size=(1, 1, 1), intensity_transform="tanh")
    pts = np.array(
        [[0.5, 0.5, 0.5, 2.0, 0.1], [0.6, 0.5, 0.5, 0.0, 0.3], [1.5, 0.5, 1.5, 1.0, 0.0], [2.0, 0.5, 0.5, 1, 0],
         [-0.1, 0.5, 0.5, 1, 0]],
        dtype=np.float32,
    )
    v = voxelize(pts, cfg)
    np.testing.assert_array_equal(v.coords, [[0, 0, 0], [1, 0, 1]])  # (z, y, x); x=2.0 and x<0 dropped
    np.testing.assert_allclose(v.features[0], [0.55, 0.5, 0.5, np.tanh(2.0) / 2, 0.2], rtol=1e-6)
    np.testing.assert_array_equal(v.num_points, [2, 1])


def test_empty():
    v = voxelize(np.zeros((0, 5), np.float32), VoxelConfig())
    assert len(v) == 0 and v.features.shape == (0, 5)
