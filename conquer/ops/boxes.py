"""Box geometry on numpy arrays: points-in-boxes tests and corners.

Boxes are 7-DoF ``x, y, z, length, width, height, heading`` (WOD convention: centre of
the box, length along the heading direction, heading about +z from +x).
"""

from __future__ import annotations

import numpy as np

# Points x boxes pairs handled at once: bounds the temporary arrays to a few tens of MB.
_PAIRS_PER_CHUNK = 4_000_000


def points_in_boxes_mask(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which points lie inside which boxes.

    Args:
        points: [N, >=3] x, y, z in the boxes' frame.
        boxes: [M, 7] boxes.
        margin: enlarge every box by this much on each side (metres).

    Returns:
        [N, M] bool.
    """
    points = np.asarray(points)
    boxes = np.asarray(boxes, dtype=np.float64)
    n, m = len(points), len(boxes)
    out = np.zeros((n, m), dtype=bool)
    if n == 0 or m == 0:
        return out
    cos_h, sin_h = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    half = boxes[:, 3:6] / 2.0 + margin
    # Cull by each box's bounding circle so only nearby pairs pay for the rotation.
    radius = np.hypot(half[:, 0], half[:, 1])
    step = max(1, _PAIRS_PER_CHUNK // m)
    for start in range(0, n, step):
        p = points[start : start + step, :3].astype(np.float64)
        dx = p[:, None, 0] - boxes[None, :, 0]
        dy = p[:, None, 1] - boxes[None, :, 1]
        # Exact test only on the (few) pairs inside a box's bounding circle.
        ii, jj = np.nonzero((dx * dx + dy * dy) <= radius[None] ** 2)
        if len(ii) == 0:
            continue
        pdx, pdy = dx[ii, jj], dy[ii, jj]
        local_x = pdx * cos_h[jj] + pdy * sin_h[jj]
        local_y = -pdx * sin_h[jj] + pdy * cos_h[jj]
        dz = p[ii, 2] - boxes[jj, 2]
        inside = (np.abs(local_x) <= half[jj, 0]) & (np.abs(local_y) <= half[jj, 1]) & (np.abs(dz) <= half[jj, 2])
        out[start + ii[inside], jj[inside]] = True
    return out


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Number of points inside each box, [M] int64."""
    return points_in_boxes_mask(points, boxes, margin).sum(axis=0).astype(np.int64)


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """BEV corners [M, 4, 2] of 7-DoF boxes, counter-clockwise from front-left."""
    boxes = np.asarray(boxes, dtype=np.float64)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    local = signs[None] * (boxes[:, None, 3:5] / 2.0)
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[:, None, 1]
    return np.stack([x, y], axis=-1)
