"""Rotated NMS per group (frame x class), vectorised, written once against the array API:
numpy for eval (no torch import), torch on CPU or CUDA for the model and GT-Aug.

Greedy NMS is sequential in score order, but its result is the fixed point of
``keep[i] = not any(keep[j] and IoU(j, i) > t for j ranked above i)``; iterating that
update from "keep all" reaches it in as many rounds as the longest suppression chain
(a handful), each round one scatter over the overlapping pairs of every frame at once.
Pairs are found without an N x N matrix: boxes are sorted by (group, x) and each box
searches the x-window its BEV circle can reach (``searchsorted``).
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace, device

from conquer.ops.index_ranges import expand_ranges
from conquer.ops.iou3d import bev_intersection_area


def _pairs_within_reach(boxes: Any, group: Any, xp: Any) -> tuple[Any, Any]:
    """(i, j) pairs, i != j, in the same group whose BEV circles may touch."""
    radius = xp.hypot(boxes[:, 3], boxes[:, 4]) / 2
    reach = radius + xp.max(radius)
    x = boxes[:, 0]
    span = float(xp.max(x) - xp.min(x)) + 4 * float(xp.max(reach)) + 1.0
    key = xp.astype(group, boxes.dtype) * span + (x - xp.min(x))
    order = xp.argsort(key, stable=True)
    sk = key[order]
    lo = xp.searchsorted(sk, key - reach, side="left")
    hi = xp.searchsorted(sk, key + reach, side="right")
    i, at = expand_ranges(lo, hi - lo)
    j = order[at]
    keep = (i != j) & (group[i] == group[j])
    i, j = i[keep], j[keep]
    d2 = (boxes[i, 0] - boxes[j, 0]) ** 2 + (boxes[i, 1] - boxes[j, 1]) ** 2
    near = d2 <= (radius[i] + radius[j]) ** 2
    return i[near], j[near]


def pair_iou(a: Any, b: Any, mode: str) -> Any:
    """IoU of box pairs [P, 7], BEV or 3D (no size checks: these are a detector's own boxes)."""
    xp = array_namespace(a, b)
    inter = bev_intersection_area(a, b)
    if mode == "bev":
        union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    elif mode == "3d":
        z_lo = xp.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
        z_hi = xp.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        inter = inter * xp.clip(z_hi - z_lo, min=0.0)
        union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    else:
        raise ValueError(f"NMS mode must be 'bev' or '3d', got {mode!r}")
    return xp.where(union > 1e-9, inter / xp.clip(union, min=1e-9), xp.zeros_like(inter))


def rotated_nms(boxes: Any, scores: Any, group: Any, iou_threshold: float = 0.7, mode: str = "bev") -> Any:
    """Greedy rotated NMS within each group; returns a keep mask [N] (bool), numpy or torch as the inputs.

    Args:
        boxes: [N, 7] x, y, z, length, width, height, heading.
        scores: [N].
        group: [N] integer group id (e.g. frame * num_classes + class); boxes of different
            groups never suppress each other.
    """
    xp = array_namespace(boxes, scores, group)
    dev = device(boxes)
    n = boxes.shape[0]
    keep = xp.ones(n, dtype=xp.bool, device=dev)
    if n <= 1:
        return keep
    boxes = xp.astype(boxes, xp.float64)
    i, j = _pairs_within_reach(boxes, group, xp)
    if i.shape[0] == 0:
        return keep
    # Rank: higher score first, ties by index (as a stable sort by score would).
    order = xp.argsort(-xp.astype(scores, xp.float64), stable=True)
    rank = xp.empty(n, dtype=order.dtype, device=dev)
    rank[order] = xp.arange(n, dtype=order.dtype, device=dev)
    ahead = rank[i] < rank[j]  # i may suppress j
    i, j = i[ahead], j[ahead]
    iou = pair_iou(boxes[i], boxes[j], mode)
    hit = iou > iou_threshold
    src, dst = i[hit], j[hit]
    for _ in range(n):
        suppressed = xp.zeros(n, dtype=xp.bool, device=dev)
        suppressed[dst[keep[src]]] = True
        new_keep = ~suppressed
        if bool(xp.all(new_keep == keep)):
            break
        keep = new_keep
    return keep
