"""Box geometry on numpy arrays: points-in-boxes tests and corners.

Boxes are 7-DoF ``x, y, z, length, width, height, heading`` (WOD convention: centre of
the box, length along the heading direction, heading about +z from +x).
"""

from __future__ import annotations

import numpy as np
from array_api_compat import array_namespace, device

# BEV grid cell (m) for candidate search: about one object across.
_CELL = 2.0


def _ranks(counts: np.ndarray) -> np.ndarray:
    """``concatenate([arange(c) for c in counts])``, vectorized."""
    return np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)


def points_in_boxes_pairs(
    points: np.ndarray, boxes: np.ndarray, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """All (point, box) pairs with the point inside the box, sorted by box then point.

    Candidates come from a BEV grid: points are sorted by cell once, and each box reads
    the cell ranges of its bounding square with ``searchsorted`` (all boxes at once),
    so only points near a box are tested exactly -- a few hundred thousand pairs for a
    300k-point frame with 80 boxes instead of 24 million.

    Args:
        points: [N, >=3] x, y, z in the boxes' frame.
        boxes: [M, 7] boxes.
        margin: enlarge every box by this much on each side (metres).

    Returns:
        ``(point_idx [P], box_idx [P])`` int64.
    """
    points = np.asarray(points)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    empty = np.zeros(0, dtype=np.int64)
    if len(points) == 0 or len(boxes) == 0:
        return empty, empty
    half = boxes[:, 3:6] / 2.0 + margin
    radius = np.hypot(half[:, 0], half[:, 1])  # BEV bounding circle
    xy = points[:, :2].astype(np.float64)
    origin = xy.min(axis=0)
    cells = np.floor((xy - origin) / _CELL).astype(np.int64)
    ncx, ncy = cells[:, 0].max() + 1, cells[:, 1].max() + 1
    key = cells[:, 1] * ncx + cells[:, 0]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    lo_cell = np.floor((boxes[:, :2] - radius[:, None] - origin) / _CELL).astype(np.int64)
    hi_cell = np.floor((boxes[:, :2] + radius[:, None] - origin) / _CELL).astype(np.int64)
    x0 = np.clip(lo_cell[:, 0], 0, ncx - 1)
    x1 = np.clip(hi_cell[:, 0], 0, ncx - 1)
    y0 = np.clip(lo_cell[:, 1], 0, ncy - 1)
    y1 = np.clip(hi_cell[:, 1], 0, ncy - 1)
    # One contiguous key range per (box, grid row).
    nrows = y1 - y0 + 1
    row_box = np.repeat(np.arange(len(boxes)), nrows)
    row_y = y0[row_box] + _ranks(nrows)
    lo = np.searchsorted(sorted_key, row_y * ncx + x0[row_box], side="left")
    hi = np.searchsorted(sorted_key, row_y * ncx + x1[row_box] + 1, side="left")
    counts = hi - lo
    box_idx = np.repeat(row_box, counts)
    point_idx = order[np.repeat(lo, counts) + _ranks(counts)]
    d = points[point_idx, :3].astype(np.float64) - boxes[box_idx, :3]
    cos_h, sin_h = np.cos(boxes[box_idx, 6]), np.sin(boxes[box_idx, 6])
    local_x = d[:, 0] * cos_h + d[:, 1] * sin_h
    local_y = -d[:, 0] * sin_h + d[:, 1] * cos_h
    h = half[box_idx]
    inside = (np.abs(local_x) <= h[:, 0]) & (np.abs(local_y) <= h[:, 1]) & (np.abs(d[:, 2]) <= h[:, 2])
    point_idx, box_idx = point_idx[inside], box_idx[inside]
    resort = np.lexsort((point_idx, box_idx))
    return point_idx[resort], box_idx[resort]


def points_in_boxes_mask(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which points lie inside which boxes: [N, M] bool (see :func:`points_in_boxes_pairs`)."""
    out = np.zeros((len(points), len(boxes)), dtype=bool)
    p, b = points_in_boxes_pairs(points, boxes, margin)
    out[p, b] = True
    return out


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Number of points inside each box, [M] int64."""
    _, b = points_in_boxes_pairs(points, boxes, margin)
    return np.bincount(b, minlength=len(boxes)).astype(np.int64)


def box_corners_bev(boxes):
    """BEV corners [M, 4, 2] of 7-DoF boxes, counter-clockwise from front-left.

    Works on numpy arrays and torch tensors alike (through the array API).
    """
    xp = array_namespace(boxes)
    signs = xp.asarray([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=boxes.dtype, device=device(boxes))
    local = signs[None, ...] * (boxes[:, None, 3:5] / 2.0)
    c, s = xp.cos(boxes[:, 6])[:, None], xp.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[:, None, 1]
    return xp.stack([x, y], axis=-1)
