"""Differentiable 3D GIoU of box pairs (torch), rotated or axis-aligned.

- ``rotated`` (the paper's "3D GIoU"): the rotated BEV overlap (``iou3d.
  bev_intersection_area``, differentiable through the clipped vertices) x z overlap.
  The enclosing region is the smaller of the two oriented rectangles that contain all
  eight BEV corners, one aligned with each box (a tight, differentiable stand-in for
  the convex hull, which it contains), times the enclosing z range.
- ``axis_aligned`` (the released code): boxes are taken axis-aligned (length along x,
  width along y) for IoU and enclosure alike; the heading is then learnt by a separate
  L1 term (see ``conquer.losses.terms``).
"""

from __future__ import annotations

import torch

from conquer.ops.boxes import box_corners_bev
from conquer.ops.iou3d import bev_intersection_area

_EPS = 1e-7


def _enclosing_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    pts = torch.cat([box_corners_bev(a), box_corners_bev(b)], dim=1)  # [P, 8, 2]
    areas = []
    for theta in (a[:, 6], b[:, 6]):
        c, s = torch.cos(theta)[:, None], torch.sin(theta)[:, None]
        u = pts[..., 0] * c + pts[..., 1] * s
        v = -pts[..., 0] * s + pts[..., 1] * c
        areas.append((u.amax(1) - u.amin(1)) * (v.amax(1) - v.amin(1)))
    return torch.minimum(areas[0], areas[1])


def _pairwise_enclosing_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """:func:`_enclosing_area` of every ``a`` [N, 7] with every ``b`` [M, 7] -> [N, M], with
    each box's corners and axes computed once (the matcher's N x M pairs would repeat them)."""
    ca, cb = box_corners_bev(a), box_corners_bev(b)  # [N, 4, 2], [M, 4, 2]

    def extent_area(own: torch.Tensor, own_corners: torch.Tensor, other_corners: torch.Tensor) -> torch.Tensor:
        # Extent of both boxes' corners along ``own``'s axes: [len(own), len(other)].
        c, s = torch.cos(own[:, 6]), torch.sin(own[:, 6])
        axes = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], 1)  # [n, 2, 2]
        mine = torch.einsum("npk,nak->nap", own_corners, axes)  # [n, 2, 4]
        theirs = torch.einsum("mpk,nak->nmap", other_corners, axes)  # [n, m, 2, 4]
        hi = torch.maximum(mine.amax(-1)[:, None], theirs.amax(-1))
        lo = torch.minimum(mine.amin(-1)[:, None], theirs.amin(-1))
        return (hi - lo).prod(-1)

    return torch.minimum(extent_area(a, ca, cb), extent_area(b, cb, ca).T)


def giou_3d(a: torch.Tensor, b: torch.Tensor, mode: str = "rotated") -> tuple[torch.Tensor, torch.Tensor]:
    """(GIoU, IoU) of pairs ``a[i]``, ``b[i]`` ([P, 7] boxes) -> two [P] tensors, computed in
    float64 (the overlap is a sum of cancelling edge terms) and returned in the input dtype."""
    dtype = a.dtype
    g, i = _giou_3d(a.double(), b.double(), mode)
    return g.to(dtype), i.to(dtype)


def _giou_3d(a: torch.Tensor, b: torch.Tensor, mode: str,
             encl_bev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    za0, za1 = a[:, 2] - a[:, 5] / 2, a[:, 2] + a[:, 5] / 2
    zb0, zb1 = b[:, 2] - b[:, 5] / 2, b[:, 2] + b[:, 5] / 2
    z_inter = (torch.minimum(za1, zb1) - torch.maximum(za0, zb0)).clamp(min=0)
    z_encl = torch.maximum(za1, zb1) - torch.minimum(za0, zb0)
    if mode == "rotated":
        # Clipping is the costly part: only pairs whose BEV bounding circles touch can
        # overlap; the others have an intersection of exactly 0.
        reach = (torch.hypot(a[:, 3], a[:, 4]) + torch.hypot(b[:, 3], b[:, 4])) / 2
        near = torch.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]) <= reach
        if bool(near.all()):
            inter_bev = bev_intersection_area(a, b)
        else:
            inter_bev = torch.zeros_like(a[:, 0])
            idx = near.nonzero().squeeze(1)
            if len(idx):
                inter_bev = inter_bev.index_put((idx,), bev_intersection_area(a[idx], b[idx]))
        if encl_bev is None:
            encl_bev = _enclosing_area(a, b)
    elif mode == "axis_aligned":
        ax0, ax1 = a[:, 0] - a[:, 3] / 2, a[:, 0] + a[:, 3] / 2
        ay0, ay1 = a[:, 1] - a[:, 4] / 2, a[:, 1] + a[:, 4] / 2
        bx0, bx1 = b[:, 0] - b[:, 3] / 2, b[:, 0] + b[:, 3] / 2
        by0, by1 = b[:, 1] - b[:, 4] / 2, b[:, 1] + b[:, 4] / 2
        ix = (torch.minimum(ax1, bx1) - torch.maximum(ax0, bx0)).clamp(min=0)
        iy = (torch.minimum(ay1, by1) - torch.maximum(ay0, by0)).clamp(min=0)
        inter_bev = ix * iy
        encl_bev = ((torch.maximum(ax1, bx1) - torch.minimum(ax0, bx0))
                    * (torch.maximum(ay1, by1) - torch.minimum(ay0, by0)))
    else:
        raise ValueError(f"GIoU mode must be 'rotated' or 'axis_aligned', got {mode!r}")
    inter = inter_bev * z_inter
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    iou = inter / union.clamp(min=_EPS)
    enclosing = (encl_bev * z_encl).clamp(min=_EPS)
    return iou - (enclosing - union) / enclosing, iou


def pairwise_giou_3d(a: torch.Tensor, b: torch.Tensor, mode: str = "rotated") -> torch.Tensor:
    """GIoU of every box of ``a`` [N, 7] with every box of ``b`` [M, 7] -> [N, M]."""
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return a.new_zeros((n, m))
    ia = torch.arange(n, device=a.device).repeat_interleave(m)
    ib = torch.arange(m, device=a.device).repeat(n)
    dtype = a.dtype
    a, b = a.double(), b.double()
    encl = _pairwise_enclosing_area(a, b).reshape(-1) if mode == "rotated" else None
    return _giou_3d(a[ia], b[ib], mode, encl)[0].reshape(n, m).to(dtype)
