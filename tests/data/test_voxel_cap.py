"""The eval voxel cap keeps a random subset over the whole frame, the same in every load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conquer.data.cache import CacheSplit
from conquer.data.dataset import CacheDataset

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def val_split(tiny_cache):
    return tiny_cache("val")


def test_eval_cap_spans_the_height_and_is_seeded_by_frame(val_split):
    cfg, split = val_split
    frames = CacheSplit(split, expect=cfg.voxel)
    full = [frames.read_frame(i).voxel_coords for i in range(len(frames))]
    cap = min(len(c) for c in full) // 3
    ds = CacheDataset(split, cfg.voxel, cap)
    for i, coords in enumerate(full):
        kept = ds[i].voxel_coords
        assert len(kept) == cap < len(coords)
        # A subset of the frame's voxels, no voxel twice.
        assert len(np.unique(kept, axis=0)) == cap
        assert np.isin(kept.view("i4,i4,i4"), coords.view("i4,i4,i4")).all()
        # Over the whole height (z is the first, slowest grid axis of the cache): the highest
        # voxels survive and the share above the median height is the frame's, not zero.
        z, zk = coords[:, 0], kept[:, 0]
        assert zk.max() >= np.quantile(z, 0.99) and zk.min() == z.min()
        mid = np.median(z)
        assert abs((zk > mid).mean() - (z > mid).mean()) < 0.1
    # Seeded by the frame alone: another dataset (other seed, reverse order) keeps the same voxels.
    again = CacheDataset(split, cfg.voxel, cap, seed=3)
    for i in reversed(range(len(full))):
        a, b = ds[i], again[i]
        assert np.array_equal(a.voxel_coords, b.voxel_coords) and np.array_equal(a.voxel_features, b.voxel_features)
    # Under the cap a frame keeps every voxel, in cache order.
    assert np.array_equal(CacheDataset(split, cfg.voxel, len(full[0]))[0].voxel_coords, full[0])
