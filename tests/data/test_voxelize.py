from __future__ import annotations

import numpy as np
import pytest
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
        intensity_transform="none", shuffle_points=False,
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
    cfg = VoxelConfig(point_cloud_range=(0, 0, 0, 2, 2, 2), voxel_size=(1, 1, 1), intensity_transform="tanh",
                      shuffle_points=False)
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
    v = voxelize(np.zeros((0, 5), np.float32), VoxelConfig(), np.random.default_rng(0))
    assert len(v) == 0 and v.features.shape == (0, 5)


def test_shuffle_is_seeded_and_changes_which_points_a_full_voxel_keeps():
    """The released code shuffles the points before voxelising: a voxel of 20 points keeps a
    uniform sample of 5 (not the first 5), the same one for the same seed; without a
    generator the shuffle is refused rather than silently unseeded."""
    cfg = VoxelConfig(point_cloud_range=(0, 0, 0, 2, 2, 2), voxel_size=(1, 1, 1), intensity_transform="none")
    assert cfg.shuffle_points  # the code's default
    pts = np.zeros((21, 5), np.float32)
    pts[:20, :3] = 0.5  # one full voxel, point k marked by its intensity k
    pts[:20, 3] = np.arange(20)
    pts[20] = [1.5, 1.5, 1.5, 7.0, 0.0]  # a voxel of one point
    first = voxelize(pts, VoxelConfig(**{**cfg.__dict__, "shuffle_points": False}))
    assert first.features[0, 3] == np.mean(np.arange(5))  # the first 5 in input order
    a = voxelize(pts, cfg, np.random.default_rng(7))
    b = voxelize(pts, cfg, np.random.default_rng(7))
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.coords, first.coords)
    np.testing.assert_array_equal(a.num_points, [5, 1])
    assert a.features[0, 3] != first.features[0, 3] and a.features[1, 3] == 7.0
    # Unbiased: over many draws every point is kept about 5 / 20 of the time, so the kept
    # intensities average the voxel's (9.5), not the first five's (2).
    means = [voxelize(pts, cfg, np.random.default_rng(s)).features[0, 3] for s in range(400)]
    assert abs(np.mean(means) - 9.5) < 0.5
    with pytest.raises(ValueError, match="shuffle_points"):
        voxelize(pts, cfg)


def _points_to_voxel_loop(points, cfg, max_voxels):
    """The released code's kernel (EFG efg/geometry/point_cloud_ops.py:57-107) as a plain loop."""
    lo = np.asarray(cfg.point_cloud_range[:3], np.float64)
    size = np.asarray(cfg.voxel_size, np.float64)
    grid = np.asarray(cfg.grid_size)
    index, kept = {}, {}
    for p in points:
        c = tuple(np.floor((np.float64(p[:3].astype(np.float32)) - lo) / size).astype(int))
        if any(x < 0 or x >= g for x, g in zip(c, grid)):
            continue
        if c not in index:
            if len(index) >= max_voxels:
                break
            index[c] = len(index)
            kept[c] = []
        if len(kept[c]) < cfg.max_points_per_voxel:
            kept[c].append(p)
    return {c[::-1]: np.mean(np.asarray(v, np.float64), axis=0) for c, v in kept.items()}


def test_first_met_cap_is_the_released_kernel():
    """Above the cap: the first voxels met in the (shuffled) order, each with its points met
    before the visit stops, exactly as the code's loop; under the cap it is plain voxelize."""
    import dataclasses

    from conquer.config import VoxelConfig
    from conquer.data.voxelize import voxelize, voxelize_first_met

    cfg = VoxelConfig(point_cloud_range=(-4.0, -4.0, -1.0, 4.0, 4.0, 1.0), voxel_size=(1.0, 1.0, 1.0),
                      max_points_per_voxel=3, shuffle_points=False, intensity_transform="none")
    rng = np.random.default_rng(5)
    points = np.concatenate([rng.normal(0, 2, (400, 3)), rng.random((400, 2))], 1).astype(np.float32)
    for cap in (5, 20, 1000):
        got = voxelize_first_met(points, cfg, None, cap)
        want = _points_to_voxel_loop(points, cfg, cap)
        assert len(got) == min(cap, len(want)) == len(want)
        for coord, feat in zip(map(tuple, got.coords), got.features):
            np.testing.assert_allclose(feat, want[coord], rtol=1e-5)
    full = voxelize(points, cfg)
    assert np.array_equal(voxelize_first_met(points, cfg, None, 10**6).coords, full.coords)
    # Shuffled: the same as the loop over the shuffled order.
    shuffled = dataclasses.replace(cfg, shuffle_points=True)
    got = voxelize_first_met(points, shuffled, np.random.default_rng(1), 8)
    inside = np.flatnonzero(np.all((points[:, :3] >= [-4, -4, -1]) & (points[:, :3] < [4, 4, 1]), axis=1))
    perm = inside[np.random.default_rng(1).permutation(len(inside))]
    want = _points_to_voxel_loop(points[perm], cfg, 8)
    assert sorted(map(tuple, got.coords)) == sorted(want)
