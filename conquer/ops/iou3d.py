"""Rotated box IoU (BEV and 3D) for many box pairs at once, in numpy float64.

The BEV overlap of two rotated rectangles is found by clipping one rectangle by the
four half-planes of the other (Sutherland-Hodgman), vectorised over pairs: at most 8
vertices survive, so every pair is a fixed-size [8, 2] polygon with a vertex count.
Written once against the array API (array-api-compat): numpy for the metric, torch
for NMS on CPU or CUDA. No library does this over arrays of pairs (shapely clips one geometry pair per call,
~3x slower here; it is the reference in the tests).

Semantics follow the WOD metric: 3D IoU = BEV overlap area x z overlap / union
volume; IoU is 0 when any length, width (or, in 3D, height) is <= 0.01 m or >= 1e6 m,
or when the union is <= 1e-6.
"""

from __future__ import annotations

import numpy as np
from array_api_compat import array_namespace, device

from conquer.ops.boxes import box_corners_bev

MIN_BOX_DIM = 1e-2
MAX_BOX_DIM = 1e6
_EPS = 1e-6
_MAX_VERTS = 8


def bev_intersection_area(a, b):
    """Overlap area of rotated BEV rectangles ``a[i]`` and ``b[i]`` ([P, 7] boxes) -> [P].

    One implementation for numpy arrays (the metric, no torch import) and torch
    tensors (NMS, CPU or CUDA), written against the array API.
    """
    xp = array_namespace(a, b)
    dev = device(a)
    p = a.shape[0]
    if p == 0:
        return xp.zeros((0,), dtype=a.dtype, device=dev)
    poly = xp.zeros((p, _MAX_VERTS, 2), dtype=a.dtype, device=dev)
    poly[:, :4, :] = box_corners_bev(a)
    n = xp.full((p,), 4, dtype=xp.int64, device=dev)
    clip = box_corners_bev(b)
    rows = xp.arange(p, device=dev)[:, None]
    slots = xp.arange(_MAX_VERTS, device=dev)[None, :]
    for e in range(4):
        e0 = clip[:, e, :]
        ed = clip[:, (e + 1) % 4, :] - e0
        valid = slots < n[:, None]
        prev = poly[rows, xp.remainder(slots - 1, xp.clip(n, min=1)[:, None]), :]
        # Side of the clip line (>= 0: inside; both rectangles are counter-clockwise).
        side_cur = ed[:, None, 0] * (poly[..., 1] - e0[:, None, 1]) - ed[:, None, 1] * (poly[..., 0] - e0[:, None, 0])
        side_prev = ed[:, None, 0] * (prev[..., 1] - e0[:, None, 1]) - ed[:, None, 1] * (prev[..., 0] - e0[:, None, 0])
        in_cur, in_prev = side_cur >= 0, side_prev >= 0
        crossing = valid & (in_cur != in_prev)
        denom = xp.where(crossing, side_prev - side_cur, xp.ones_like(side_cur))
        t = xp.where(crossing, side_prev / denom, xp.zeros_like(side_cur))
        inter = prev + t[..., None] * (poly - prev)
        # Each input vertex emits [the crossing point if its edge crosses] then [itself if inside].
        emit_cur = valid & in_cur
        cross_i = xp.astype(crossing, xp.int64)
        counts = cross_i + xp.astype(emit_cur, xp.int64)
        start = xp.cumsum(counts, axis=1) - counts
        new = xp.zeros_like(poly)
        r_i, s_i = xp.nonzero(crossing)
        new[r_i, start[r_i, s_i], :] = inter[r_i, s_i, :]
        r_c, s_c = xp.nonzero(emit_cur)
        new[r_c, start[r_c, s_c] + cross_i[r_c, s_c], :] = poly[r_c, s_c, :]
        poly = new
        n = xp.clip(xp.sum(counts, axis=1), max=_MAX_VERTS)
    valid = slots < n[:, None]
    nxt = poly[rows, xp.remainder(slots + 1, xp.clip(n, min=1)[:, None]), :]
    terms = xp.where(valid, poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1], xp.zeros_like(poly[..., 0]))
    area = 0.5 * xp.sum(terms, axis=1)
    return xp.where(n >= 3, xp.abs(area), xp.zeros_like(area))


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


def iou_upper_bound(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A cheap upper bound of the 3D IoU of pairs: the overlap of the footprints' axis-aligned
    bounding boxes (capped by the smaller footprint) stands in for the rotated overlap."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)

    def half_extent(box):
        c, s = np.abs(np.cos(box[:, 6])), np.abs(np.sin(box[:, 6]))
        return box[:, 3] / 2 * c + box[:, 4] / 2 * s, box[:, 3] / 2 * s + box[:, 4] / 2 * c

    ax, ay = half_extent(a)
    bx, by = half_extent(b)
    ox = np.clip(np.minimum(a[:, 0] + ax, b[:, 0] + bx) - np.maximum(a[:, 0] - ax, b[:, 0] - bx), 0, None)
    oy = np.clip(np.minimum(a[:, 1] + ay, b[:, 1] + by) - np.maximum(a[:, 1] - ay, b[:, 1] - by), 0, None)
    area = np.minimum(ox * oy, np.minimum(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]))
    oz = np.clip(
        np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2) - np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2),
        0, None,
    )
    inter = area * oz
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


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
