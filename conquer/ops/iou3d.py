"""Rotated box IoU (BEV and 3D) for many box pairs at once, in numpy float64.

The BEV overlap area of two rotated rectangles is computed from the parts of each
one's edges inside the other (Green's theorem), vectorised over pairs with fixed shapes.
Written once against the array API (array-api-compat): numpy for the metric, torch
for NMS on CPU or CUDA; for numpy float64 pairs the compiled ``_overlap_kernel.c`` does the same
arithmetic where it is built. No library does this over arrays of pairs (shapely clips one geometry pair per call,
~3x slower here; it is the reference in the tests).

Semantics follow the WOD metric: 3D IoU = BEV overlap area x z overlap / union
volume; IoU is 0 when any length, width (or, in 3D, height) is <= 0.01 m or >= 1e6 m,
or when the union is <= 1e-6.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace, device

from conquer.ops.boxes import box_corners_bev

#: The version of ``_overlap_kernel.c`` this module calls; a build of another version is not used.
KERNEL_VERSION = 4
try:
    import conquer.ops._overlap_kernel as _KERNEL
except ImportError:  # not built (no C compiler at install): the numpy path, same bits, ~20x slower a pair
    _KERNEL = None
if getattr(_KERNEL, "VERSION", None) != KERNEL_VERSION:
    _KERNEL = None

MIN_BOX_DIM = 1e-2
MAX_BOX_DIM = 1e6
_EPS = 1e-6


def _inside_parts(p: Any, q: Any, strict: bool, xp: Any) -> Any:
    """Sum over the edges of polygons ``p`` of ``cross(s, e) / 2`` for the part of each edge
    inside polygon ``q`` ([P, 4, 2] counter-clockwise corners) -> [P]."""
    p0 = p  # edge starts
    p1 = xp.concat([p[:, 1:, :], p[:, :1, :]], axis=1)  # edge ends
    d = p1 - p0
    t_lo = xp.zeros(p.shape[:2], dtype=p.dtype, device=device(p))
    t_hi = xp.ones(p.shape[:2], dtype=p.dtype, device=device(p))
    empty = xp.zeros(p.shape[:2], dtype=xp.bool, device=device(p))
    for e in range(4):
        e0 = q[:, e : e + 1, :]
        ed = q[:, (e + 1) % 4 : (e + 1) % 4 + 1, :] - e0
        # Signed side of the clip line along the edge: s0 + t * ds (>= 0 is inside).
        s0 = ed[..., 0] * (p0[..., 1] - e0[..., 1]) - ed[..., 1] * (p0[..., 0] - e0[..., 0])
        ds = ed[..., 0] * d[..., 1] - ed[..., 1] * d[..., 0]
        safe = xp.where(ds == 0, xp.ones_like(ds), ds)
        t = -s0 / safe
        t_lo = xp.where(ds > 0, xp.maximum(t_lo, t), t_lo)
        t_hi = xp.where(ds < 0, xp.minimum(t_hi, t), t_hi)
        outside = (s0 <= 0) if strict else (s0 < 0)
        empty = empty | ((ds == 0) & outside)
    keep = (~empty) & (t_hi > t_lo)
    a0 = p0 + t_lo[..., None] * d
    a1 = p0 + t_hi[..., None] * d
    parts = 0.5 * (a0[..., 0] * a1[..., 1] - a1[..., 0] * a0[..., 1])
    return xp.sum(xp.where(keep, parts, xp.zeros_like(parts)), axis=1)


def bev_intersection_area(a, b):
    """Overlap area of rotated BEV rectangles ``a[i]`` and ``b[i]`` ([P, 7] boxes) -> [P].

    Green's theorem: the overlap's boundary is the parts of each rectangle's edges that
    lie inside the other, so the area is the sum of ``cross(start, end) / 2`` over those
    parts, each found by clipping the edge's parameter range against the other's four
    half-planes. Fixed shapes, no scatter: fast on numpy and torch. Edges lying on the
    other rectangle's boundary are counted once (inclusive for ``a``, strict for ``b``).
    One implementation for numpy arrays (the metric, no torch import) and torch tensors
    (NMS, CPU or CUDA), written against the array API.
    """
    xp = array_namespace(a, b)
    if a.shape[0] == 0:
        return xp.zeros((0,), dtype=a.dtype, device=device(a))
    ca, cb = box_corners_bev(a), box_corners_bev(b)
    # Translate to a common local origin: the cross products then stay well conditioned.
    origin = a[:, None, 0:2]
    ca, cb = ca - origin, cb - origin
    if _KERNEL is not None and isinstance(ca, np.ndarray) and ca.dtype == np.float64:
        out = np.empty(len(ca))
        _KERNEL.overlap(np.ascontiguousarray(ca), np.ascontiguousarray(cb), out)
        return out
    area = _inside_parts(ca, cb, False, xp) + _inside_parts(cb, ca, True, xp)
    return xp.clip(area, min=0.0)


def pair_kernel():
    """The compiled kernel module (its ``frame_pairs`` serves :mod:`conquer.eval.candidate_pairs`), or None
    where it is not built."""
    return _KERNEL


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


def half_extents(box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half extents (x, y) [N] each of the axis-aligned bounding box of each footprint ([N, 7] boxes)."""
    c, s = np.abs(np.cos(box[:, 6])), np.abs(np.sin(box[:, 6]))
    return box[:, 3] / 2 * c + box[:, 4] / 2 * s, box[:, 3] / 2 * s + box[:, 4] / 2 * c


def iou_upper_bound(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A cheap upper bound of the 3D IoU of pairs: the overlap of the footprints' axis-aligned
    bounding boxes (capped by the smaller footprint) stands in for the rotated overlap."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    ax, ay = half_extents(a)
    bx, by = half_extents(b)
    ox = np.clip(np.minimum(a[:, 0] + ax, b[:, 0] + bx) - np.maximum(a[:, 0] - ax, b[:, 0] - bx), 0, None)
    oy = np.clip(np.minimum(a[:, 1] + ay, b[:, 1] + by) - np.maximum(a[:, 1] - ay, b[:, 1] - by), 0, None)
    area = np.minimum(ox * oy, np.minimum(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]))
    oz = np.clip(
        np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        - np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2),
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
