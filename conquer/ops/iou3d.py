"""Rotated box IoU (BEV and 3D) for many box pairs at once, in numpy float64.

The BEV overlap of two rotated rectangles is found by clipping one rectangle by the
four half-planes of the other (Sutherland-Hodgman), vectorised over pairs: at most 8
vertices survive, so every pair is a fixed-size [8, 2] polygon with a vertex count.
Written in torch so NMS can run it on CUDA too; numpy front ends serve the metric.
No library does this over arrays of pairs (shapely clips one geometry pair per call,
~3x slower here; it is the reference in the tests).

Semantics follow the WOD metric: 3D IoU = BEV overlap area x z overlap / union
volume; IoU is 0 when any length, width (or, in 3D, height) is <= 0.01 m or >= 1e6 m,
or when the union is <= 1e-6.
"""

from __future__ import annotations

import numpy as np
import torch

MIN_BOX_DIM = 1e-2
MAX_BOX_DIM = 1e6
_EPS = 1e-6
_MAX_VERTS = 8


def _corners_bev(boxes: torch.Tensor) -> torch.Tensor:
    """BEV corners [P, 4, 2], counter-clockwise (torch twin of ``boxes.box_corners_bev``)."""
    signs = torch.tensor([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=boxes.dtype, device=boxes.device)
    local = signs[None] * (boxes[:, None, 3:5] / 2.0)
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[:, None, 1]
    return torch.stack([x, y], dim=-1)


def bev_intersection_area_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Overlap area of rotated BEV rectangles ``a[i]`` and ``b[i]`` ([P, 7]) -> [P]; CPU or CUDA."""
    p = a.shape[0]
    dev, dt = a.device, a.dtype
    if p == 0:
        return torch.zeros(0, dtype=dt, device=dev)
    poly = torch.zeros((p, _MAX_VERTS, 2), dtype=dt, device=dev)
    poly[:, :4] = _corners_bev(a)
    n = torch.full((p,), 4, dtype=torch.long, device=dev)
    clip = _corners_bev(b)
    rows = torch.arange(p, device=dev)[:, None]
    slots = torch.arange(_MAX_VERTS, device=dev)[None, :]
    for e in range(4):
        e0 = clip[:, e]
        ed = clip[:, (e + 1) % 4] - e0
        valid = slots < n[:, None]
        prev = poly[rows, (slots - 1) % n.clamp(min=1)[:, None]]
        # Side of the clip line (>= 0: inside, the rectangles are counter-clockwise).
        side_cur = ed[:, None, 0] * (poly[..., 1] - e0[:, None, 1]) - ed[:, None, 1] * (poly[..., 0] - e0[:, None, 0])
        side_prev = ed[:, None, 0] * (prev[..., 1] - e0[:, None, 1]) - ed[:, None, 1] * (prev[..., 0] - e0[:, None, 0])
        in_cur, in_prev = side_cur >= 0, side_prev >= 0
        crossing = valid & (in_cur != in_prev)
        denom = torch.where(crossing, side_prev - side_cur, torch.ones_like(side_cur))
        t = torch.where(crossing, side_prev / denom, torch.zeros_like(side_cur))
        inter = prev + t[..., None] * (poly - prev)
        # Each input vertex emits [the crossing point if the edge crosses] then [itself if inside].
        emit_cur = valid & in_cur
        counts = crossing.long() + emit_cur.long()
        start = torch.cumsum(counts, dim=1) - counts
        new = torch.zeros_like(poly)
        r_i, s_i = torch.nonzero(crossing, as_tuple=True)
        new[r_i, start[r_i, s_i]] = inter[r_i, s_i]
        r_c, s_c = torch.nonzero(emit_cur, as_tuple=True)
        new[r_c, start[r_c, s_c] + crossing[r_c, s_c].long()] = poly[r_c, s_c]
        poly = new
        n = counts.sum(dim=1).clamp(max=_MAX_VERTS)
    valid = slots < n[:, None]
    nxt = poly[rows, (slots + 1) % n.clamp(min=1)[:, None]]
    terms = torch.where(valid, poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1], torch.zeros_like(poly[..., 0]))
    area = 0.5 * terms.sum(dim=1)
    return torch.where(n >= 3, area.abs(), torch.zeros_like(area))


def bev_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """numpy front end of :func:`bev_intersection_area_torch` (float64)."""
    ta = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64)).reshape(-1, 7)
    tb = torch.from_numpy(np.ascontiguousarray(b, dtype=np.float64)).reshape(-1, 7)
    return bev_intersection_area_torch(ta, tb).numpy()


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
