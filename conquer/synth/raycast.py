"""Ray casting against the ground plane and oriented boxes: the first two hits of each ray."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.synth.lidar import LidarSpec

#: Range image columns whose rays are tested together against one azimuth sector's boxes.
_COLUMNS_PER_CHUNK = 32
#: Hit code of a ray that hits nothing, and of one that hits the ground (objects are >= 0).
NO_HIT, GROUND = -2, -1


def raycast(
    origins: np.ndarray,
    dirs: np.ndarray,
    center: np.ndarray,
    half: np.ndarray,
    heading: np.ndarray,
) -> np.ndarray:
    """Entry distance of each ray into each oriented box ([R, M], inf for a miss).

    Slab test in each box's frame; rays are unit vectors, so the distance is the range.
    """
    c, s = np.cos(heading), np.sin(heading)
    rel = origins[:, None, :] - center[None]
    ox = rel[..., 0] * c + rel[..., 1] * s
    oy = -rel[..., 0] * s + rel[..., 1] * c
    oz = rel[..., 2]
    dx = dirs[:, None, 0] * c + dirs[:, None, 1] * s
    dy = -dirs[:, None, 0] * s + dirs[:, None, 1] * c
    dz = np.broadcast_to(dirs[:, None, 2], ox.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.full(ox.shape, -np.inf)
        far = np.full(ox.shape, np.inf)
        for o, d, h in ((ox, dx, half[:, 0]), (oy, dy, half[:, 1]), (oz, dz, half[:, 2])):
            t1 = (-h - o) / d
            t2 = (h - o) / d
            near = np.maximum(near, np.minimum(t1, t2))
            far = np.minimum(far, np.maximum(t1, t2))
    hit = (near <= far) & (near > 1e-6)
    return np.where(hit, near, np.inf)


def nearest_per_owner(t: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance into each owner's union of surfaces.

    ``t`` [R, C] distances to C surfaces whose ``owner`` [C] ascends -> ([R, K], [K]) over
    the K distinct owners. Collapsing parts first keeps the second return on the next
    object behind, as with one box per object, rather than on another part of the same.
    """
    if t.shape[1] == 0:
        return t, owner
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    return np.minimum.reduceat(t, starts, axis=1), owner[starts]


@dataclass
class Hits:
    """The first two hits along each ray (arrays over rays)."""

    first: np.ndarray  # [N] range of the nearest hit, inf for none
    first_idx: np.ndarray  # [N] what it hit: NO_HIT, GROUND or the owning object's index
    second: np.ndarray  # [N] range of the next hit behind it, inf for none
    second_idx: np.ndarray  # [N] as first_idx


@dataclass
class _Sectors:
    """Where each box lies as seen from the lidar, for angular culling (arrays over boxes)."""

    az: np.ndarray  # [S] azimuth of the box centre
    halfwidth: np.ndarray  # [S] half the azimuth range the box can cover
    dist: np.ndarray  # [S] BEV distance of the box centre
    radius: np.ndarray  # [S] BEV radius bounding the box (with a margin)
    in_range: np.ndarray  # [S] bool: some of the box may be within the lidar's range

    def candidates(self, chunk_az: np.ndarray) -> np.ndarray:
        """Indices of the boxes a chunk of rays with azimuths ``chunk_az`` [H, C] may hit."""
        ref = chunk_az[0, 0]
        dev = np.angle(np.exp(1j * (chunk_az - ref)))
        mid = ref + (dev.max() + dev.min()) / 2
        spread = (dev.max() - dev.min()) / 2
        gap = np.abs(np.angle(np.exp(1j * (self.az - mid))))
        near_enough = (gap <= spread + self.halfwidth + 0.02) | (self.dist <= self.radius)
        return np.flatnonzero(self.in_range & near_enough)


def _sectors(lidar: LidarSpec, center: np.ndarray, half: np.ndarray) -> _Sectors:
    """Azimuth sectors of boxes with centres [S, 3] and half sizes [S, 3]."""
    box_rel = center[:, :2] - lidar.extrinsic[:2, 3]
    dist = np.linalg.norm(box_rel, axis=1)
    radius = np.hypot(half[:, 0], half[:, 1]) + 0.2
    return _Sectors(
        az=np.arctan2(box_rel[:, 1], box_rel[:, 0]),
        halfwidth=np.arcsin(np.clip(radius / np.maximum(dist, 1e-6), 0.0, 1.0)),
        dist=dist,
        radius=radius,
        in_range=dist - radius < lidar.max_range,
    )


def first_two_hits(
    lidar: LidarSpec,
    origins: np.ndarray,
    dirs: np.ndarray,
    boxes: tuple[np.ndarray, np.ndarray, np.ndarray],
    owner: np.ndarray,
) -> Hits:
    """Cast the lidar's H x W rays (``origins``, ``dirs`` [H * W, 3]) against the ground
    plane z = 0 and the boxes (centre [S, 3], half size [S, 3], heading [S]); a box hit
    is reported as its ``owner`` [S] (ascending).

    Each chunk of columns only tests the boxes in its azimuth sector.
    """
    center, half, heading = boxes
    h, w = lidar.rows, lidar.cols
    n = len(dirs)
    first = np.full(n, np.inf)
    first_idx = np.full(n, NO_HIT, dtype=np.int64)
    second = np.full(n, np.inf)
    second_idx = np.full(n, NO_HIT, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ground = np.where(dirs[:, 2] < -1e-9, -origins[:, 2] / dirs[:, 2], np.inf)
    sectors = _sectors(lidar, center, half)
    ray_az = np.arctan2(dirs[:, 1], dirs[:, 0]).reshape(h, w)
    flat_idx = np.arange(n).reshape(h, w)
    for c0 in range(0, w, _COLUMNS_PER_CHUNK):
        cand = sectors.candidates(ray_az[:, c0 : c0 + _COLUMNS_PER_CHUNK])
        idx = flat_idx[:, c0 : c0 + _COLUMNS_PER_CHUNK].reshape(-1)
        t_obj = (
            raycast(origins[idx], dirs[idx], center[cand], half[cand], heading[cand])
            if len(cand)
            else np.zeros((len(idx), 0))
        )
        t_obj, cand_owner = nearest_per_owner(t_obj, owner[cand])
        t_all = np.concatenate([ground[idx, None], t_obj], axis=1)  # column 0 = ground
        surf_ids = np.concatenate([[GROUND], cand_owner])
        order = np.argsort(t_all, axis=1)[:, :2]
        rows_ = np.arange(len(idx))
        first[idx] = t_all[rows_, order[:, 0]]
        first_idx[idx] = surf_ids[order[:, 0]]
        if t_all.shape[1] > 1:
            second[idx] = t_all[rows_, order[:, 1]]
            second_idx[idx] = surf_ids[order[:, 1]]
    return Hits(first=first, first_idx=first_idx, second=second, second_idx=second_idx)
