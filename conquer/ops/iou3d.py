"""Rotated box IoU (BEV and 3D) for many box pairs at once, in numpy float64.

The BEV overlap of two rotated rectangles is found by clipping one rectangle by the
four half-planes of the other (Sutherland-Hodgman), vectorised over pairs: at most 8
vertices survive, so every pair is a fixed-size [8, 2] polygon with a vertex count.
No library does this over arrays of pairs (shapely does one geometry pair per call;
it is the reference in the tests).

Semantics follow the WOD metric: 3D IoU = BEV overlap area x z overlap / union
volume; IoU is 0 when any length, width (or, in 3D, height) is <= 0.01 m or >= 1e6 m,
or when the union is <= 1e-6.
"""

from __future__ import annotations

import numpy as np

from conquer.ops.boxes import box_corners_bev

MIN_BOX_DIM = 1e-2
MAX_BOX_DIM = 1e6
_EPS = 1e-6
_MAX_VERTS = 8


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def bev_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Overlap area of rotated BEV rectangles ``a[i]`` and ``b[i]`` ([P, 7] boxes) -> [P]."""
    p = len(a)
    if p == 0:
        return np.zeros(0)
    poly = np.zeros((p, _MAX_VERTS, 2))
    poly[:, :4] = box_corners_bev(a)  # counter-clockwise
    n = np.full(p, 4, dtype=np.int64)
    clip = box_corners_bev(b)
    rows = np.arange(p)
    slots = np.arange(_MAX_VERTS)
    for e in range(4):
        e0 = clip[:, e]
        e1 = clip[:, (e + 1) % 4]
        ex, ey = (e1 - e0).T
        valid = slots[None, :] < n[:, None]  # [P, 8]
        prev_idx = (slots[None, :] - 1) % np.maximum(n[:, None], 1)
        cur = poly
        prev = poly[rows[:, None], prev_idx]
        side_cur = _cross(ex[:, None], ey[:, None], cur[..., 0] - e0[:, None, 0], cur[..., 1] - e0[:, None, 1])
        side_prev = _cross(ex[:, None], ey[:, None], prev[..., 0] - e0[:, None, 0], prev[..., 1] - e0[:, None, 1])
        in_cur = side_cur >= 0
        in_prev = side_prev >= 0
        crossing = valid & (in_cur != in_prev)
        # Intersection of segment prev->cur with the clip line.
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(crossing, side_prev / (side_prev - side_cur), 0.0)
        inter = prev + t[..., None] * (cur - prev)
        # Each input vertex emits: [intersection if crossing] then [itself if inside].
        emit_inter = crossing
        emit_cur = valid & in_cur
        counts = emit_inter.astype(np.int64) + emit_cur
        start = np.cumsum(counts, axis=1) - counts
        new = np.zeros_like(poly)
        r_i, s_i = np.nonzero(emit_inter)
        new[r_i, start[r_i, s_i]] = inter[r_i, s_i]
        r_c, s_c = np.nonzero(emit_cur)
        new[r_c, start[r_c, s_c] + emit_inter[r_c, s_c]] = cur[r_c, s_c]
        poly = new
        n = np.minimum(counts.sum(axis=1), _MAX_VERTS)
    # Shoelace over the n vertices (wrapping at n).
    valid = slots[None, :] < n[:, None]
    nxt_idx = (slots[None, :] + 1) % np.maximum(n[:, None], 1)
    nxt = poly[rows[:, None], nxt_idx]
    terms = np.where(valid, poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1], 0.0)
    area = 0.5 * terms.sum(axis=1)
    return np.where(n >= 3, np.abs(area), 0.0)


def _dims_ok(boxes: np.ndarray, with_height: bool) -> np.ndarray:
    cols = [3, 4, 5] if with_height else [3, 4]
    d = boxes[:, cols]
    ok = np.all(d > MIN_BOX_DIM, axis=1)
    # The metric also rejects huge heights for BEV, as its size check runs first for any box type.
    return ok & np.all(boxes[:, 3:6] < MAX_BOX_DIM, axis=1)


def iou_bev_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU of pairs ``a[i]``, ``b[i]`` ([P, 7]) -> [P] float64."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    ok = _dims_ok(a, False) & _dims_ok(b, False)
    inter = np.zeros(len(a))
    inter[ok] = bev_intersection_area(a[ok], b[ok])
    union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(ok & (union > _EPS), inter / union, 0.0)
    return np.clip(iou, 0.0, 1.0)


def iou_3d_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated 3D IoU of pairs ``a[i]``, ``b[i]`` ([P, 7]) -> [P] float64."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    z_lo = np.maximum(a[:, 2] - a[:, 5] * 0.5, b[:, 2] - b[:, 5] * 0.5)
    z_hi = np.minimum(a[:, 2] + a[:, 5] * 0.5, b[:, 2] + b[:, 5] * 0.5)
    ok = _dims_ok(a, True) & _dims_ok(b, True) & (z_lo <= z_hi)
    inter = np.zeros(len(a))
    inter[ok] = bev_intersection_area(a[ok], b[ok]) * (z_hi[ok] - z_lo[ok])
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(ok & (union > _EPS), inter / union, 0.0)
    return np.clip(iou, 0.0, 1.0)


def iou_matrix(a: np.ndarray, b: np.ndarray, mode: str = "3d") -> np.ndarray:
    """IoU of every box of ``a`` [N, 7] with every box of ``b`` [M, 7] -> [N, M].

    Pairs whose BEV bounding circles do not touch are 0 without clipping.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    ra = np.hypot(a[:, 3], a[:, 4]) / 2
    rb = np.hypot(b[:, 3], b[:, 4]) / 2
    d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
    i, j = np.nonzero(d2 <= (ra[:, None] + rb[None, :]) ** 2)
    fn = iou_3d_pairs if mode == "3d" else iou_bev_pairs
    out[i, j] = fn(a[i], b[j])
    return out
