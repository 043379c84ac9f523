"""Rotated NMS per group (frame x class), vectorised in torch, CPU and CUDA.

Greedy NMS is sequential in score order, but its result is the fixed point of
``keep[i] = not any(keep[j] and IoU(j, i) > t for j ranked above i)``; iterating that
update from "keep all" reaches it in as many rounds as the longest suppression chain
(a handful), each round one scatter over the overlapping pairs of every frame at once.
Pairs are found without an N x N matrix: boxes are sorted by (group, x) and each box
searches the x-window its BEV circle can reach (``torch.searchsorted``).
"""

from __future__ import annotations

import torch

from conquer.ops.iou3d import bev_intersection_area


def _pairs_within_reach(boxes: torch.Tensor, group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(i, j) pairs, i != j, in the same group whose BEV circles may touch."""
    n = boxes.shape[0]
    radius = torch.hypot(boxes[:, 3], boxes[:, 4]) / 2
    reach = radius + radius.max()
    x = boxes[:, 0]
    span = float((x.max() - x.min()).item()) + 4 * float(reach.max().item()) + 1.0
    key = group.to(boxes.dtype) * span + (x - x.min())
    order = torch.argsort(key)
    sk = key[order]
    lo = torch.searchsorted(sk, key - reach, side="left")
    hi = torch.searchsorted(sk, key + reach, side="right")
    counts = hi - lo
    i = torch.repeat_interleave(torch.arange(n, device=boxes.device), counts)
    within = torch.arange(int(counts.sum().item()), device=boxes.device) - torch.repeat_interleave(
        torch.cumsum(counts, 0) - counts, counts
    )
    j = order[torch.repeat_interleave(lo, counts) + within]
    keep = (i != j) & (group[i] == group[j])
    i, j = i[keep], j[keep]
    d2 = (boxes[i, 0] - boxes[j, 0]) ** 2 + (boxes[i, 1] - boxes[j, 1]) ** 2
    near = d2 <= (radius[i] + radius[j]) ** 2
    return i[near], j[near]


def pair_iou(a: torch.Tensor, b: torch.Tensor, mode: str) -> torch.Tensor:
    """IoU of box pairs, BEV or 3D (no size checks: these are a detector's own boxes)."""
    inter = bev_intersection_area(a, b)
    if mode == "bev":
        union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    elif mode == "3d":
        z_lo = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
        z_hi = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        inter = inter * (z_hi - z_lo).clamp(min=0)
        union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    else:
        raise ValueError(f"NMS mode must be 'bev' or '3d', got {mode!r}")
    return torch.where(union > 1e-9, inter / union.clamp(min=1e-9), torch.zeros_like(inter))


def rotated_nms(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    group: torch.Tensor,
    iou_threshold: float = 0.7,
    mode: str = "bev",
) -> torch.Tensor:
    """Greedy rotated NMS within each group; returns a keep mask [N] (bool).

    Args:
        boxes: [N, 7] x, y, z, length, width, height, heading.
        scores: [N].
        group: [N] integer group id (e.g. frame * num_classes + class); boxes of different
            groups never suppress each other.
    """
    n = boxes.shape[0]
    keep = torch.ones(n, dtype=torch.bool, device=boxes.device)
    if n <= 1:
        return keep
    boxes = boxes.to(torch.float64)
    i, j = _pairs_within_reach(boxes, group)
    if i.numel() == 0:
        return keep
    # Rank: higher score first, ties by index (as a stable sort by score would).
    order = torch.argsort(-scores.to(torch.float64), stable=True)
    rank = torch.empty(n, dtype=torch.long, device=boxes.device)
    rank[order] = torch.arange(n, device=boxes.device)
    ahead = rank[i] < rank[j]  # i may suppress j
    i, j = i[ahead], j[ahead]
    iou = pair_iou(boxes[i], boxes[j], mode)
    hit = iou > iou_threshold
    src, dst = i[hit], j[hit]
    for _ in range(n):
        suppressed = torch.zeros(n, dtype=torch.bool, device=boxes.device)
        suppressed[dst[keep[src]]] = True
        new_keep = ~suppressed
        if torch.equal(new_keep, keep):
            break
        keep = new_keep
    return keep
