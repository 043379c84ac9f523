"""Points -> voxels with mean features (SECOND / CenterPoint "MeanVFE"), in numpy.

Semantics follow spconv's ``PointToVoxel`` as the released code uses it: points outside
the range are dropped, the first ``max_points_per_voxel`` points (in input order) of
each voxel are kept and averaged; with ``voxel.shuffle_points`` (the code's PointShuffle)
the input order is a random permutation drawn from the generator passed in. Written in
numpy rather than calling spconv so the prepare workers need no torch, and so the choice of
kept points is explicit;
``tests/data/test_voxelize.py`` checks it against spconv's implementation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from conquer.config import VoxelConfig


@dataclass
class Voxels:
    """Voxelized frame: ``coords`` [V, 3] int32 (z, y, x), ``features`` [V, C] float32
    (mean of the kept points), ``num_points`` [V] int32 (points averaged, <= max)."""

    coords: np.ndarray
    features: np.ndarray
    num_points: np.ndarray

    def __len__(self) -> int:
        return len(self.coords)


def point_features(points: np.ndarray, cfg: VoxelConfig) -> np.ndarray:
    """Per-point input features (x, y, z, intensity, elongation) with the configured intensity transform."""
    feats = np.asarray(points, dtype=np.float32)
    if cfg.intensity_transform == "tanh" and feats.shape[1] > 3:
        feats = feats.copy()
        feats[:, 3] = np.tanh(feats[:, 3])
    return feats


def grid_index(xyz: np.ndarray, cfg: VoxelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's voxel index [N, 3] (x, y, z), whether it lies in the grid [N] bool, and its
    voxel key [N] (z-major; meaningful only inside). ``xyz`` [N, 3] float32, compared in float64."""
    lo = np.asarray(cfg.point_cloud_range[:3], dtype=np.float64)
    size = np.asarray(cfg.voxel_size, dtype=np.float64)
    grid = np.asarray(cfg.grid_size, dtype=np.int64)
    idx = np.floor((xyz.astype(np.float64) - lo) / size).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < grid), axis=1)
    key = (idx[:, 2] * grid[1] + idx[:, 1]) * grid[0] + idx[:, 0]
    return idx, inside, key


def voxelize(points: np.ndarray, cfg: VoxelConfig, rng: np.random.Generator | None = None) -> Voxels:
    """Voxelize ``points`` [N, C] (x, y, z first) on ``cfg``'s grid; voxels sorted by (z, y, x).

    With ``cfg.shuffle_points`` a voxel keeps a uniform sample of its points, drawn with
    ``rng`` (required then, so that every caller says how its draws are seeded).
    """
    if cfg.shuffle_points and rng is None:
        raise ValueError("voxel.shuffle_points needs a random generator (seeded by the caller)")
    feats = point_features(points, cfg)
    idx, inside, key = grid_index(feats[:, :3], cfg)
    idx, feats, key = idx[inside], feats[inside], key[inside]
    if len(idx) == 0:
        c = feats.shape[1]
        return Voxels(np.zeros((0, 3), np.int32), np.zeros((0, c), np.float32), np.zeros(0, np.int32))
    if cfg.shuffle_points:
        # A random input order without moving the points: sort a permutation of the keys.
        perm = rng.permutation(len(key))
        order = perm[np.argsort(key[perm], kind="stable")]
    else:
        order = np.argsort(key, kind="stable")  # stable: input order within a voxel decides who is kept
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(key_sorted)]))
    rank = np.arange(len(key_sorted)) - starts[group]
    keep = rank < cfg.max_points_per_voxel
    kept_order, kept_group = order[keep], group[keep]
    counts = np.bincount(kept_group, minlength=len(starts))
    # Kept points are contiguous per voxel in sorted order, so a segmented sum does it.
    kept_starts = np.r_[0, np.cumsum(counts)[:-1]]
    sums = np.add.reduceat(feats[kept_order].astype(np.float64), kept_starts, axis=0)
    means = (sums / counts[:, None]).astype(np.float32)
    first = idx[order[starts]]
    coords = first[:, ::-1].astype(np.int32)  # (z, y, x), as spconv expects
    return Voxels(coords, means, counts.astype(np.int32))


def voxelize_first_met(points: np.ndarray, cfg: VoxelConfig, rng: np.random.Generator | None,
                       max_voxels: int) -> Voxels:
    """At most ``max_voxels`` voxels as the released code caps them (spconv-style
    ``points_to_voxel``, EFG efg/geometry/point_cloud_ops.py:57-107): the points are visited in
    (shuffled) order, a voxel is created when first met, and the visit stops at the first point
    that would create one more, so the kept voxels are the first met (favouring the voxels with
    many points) and each keeps its first points met before the stop."""
    if cfg.shuffle_points and rng is None:
        raise ValueError("voxel.shuffle_points needs a random generator (seeded by the caller)")
    _, inside, key = grid_index(np.asarray(points[:, :3], dtype=np.float32), cfg)
    inside = np.flatnonzero(inside)
    visit = inside[rng.permutation(len(inside))] if cfg.shuffle_points else inside
    _, first = np.unique(key[visit], return_index=True)  # each voxel's first visit
    if len(first) > max_voxels:
        visit = visit[: np.sort(first)[max_voxels]]  # the visit stops at the (cap + 1)-th new voxel
    # The visiting order is now the input order: voxelize keeps each voxel's first points in it.
    return voxelize(np.asarray(points)[visit], dataclasses.replace(cfg, shuffle_points=False))
