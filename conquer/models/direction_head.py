"""Which end of a box is its front: the BEV map read at both ends of the box, compared.

A box regressed by its axis alone (``heading_regression = "axis"``) still needs its
direction: whether to turn it by pi. A logit read from the query's state sees the object
as a whole, and BoxAttention's symmetric grid reads both ends alike. This head looks at
the two ends themselves. For a box ``(centre, length, width, heading)`` it samples the map
(bilinearly) on a ``points = (n_u, n_v)`` grid over the box's front half (``u`` in (0, 1/2]
of the length along the heading, ``v`` across the width) and on the mirror grid over its
back half (each point reflected through the centre, ``(u, v) -> (-u, -v)``), and scores

    turn = g(back, front) - g(front, back)

with ``g`` an MLP on the two halves' features in that order ("the first is the front").
A small object (a pedestrian within one cell) has halves a bilinear read can barely tell
apart, so a second term reads the map at the box centre: an MLP ``f`` turns it into a
vector in the map's frame (where the object's front points, as the features see it), and
``turn -= f(centre) . (cos h, sin h)``. Turning the box by pi swaps the two grids point for
point and negates the heading vector, so ``turn`` changes sign exactly: the head cannot
prefer one heading of an axis over the other except from what it reads. ``turn > 0``
means the box must be turned by pi.

Coordinates are BoxAttention's (:mod:`conquer.models.box_attention`): normalised BEV
``(cx, cy, length / x extent, width / y extent, heading)``, the rotation done in normalised
coordinates (a true rotation on the square ranges used here).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conquer.models.transformer import MLP


class BoxEndsDirection(nn.Module):
    """The direction logit of boxes from a BEV map read at their two ends.

    Args:
        in_channels: channels of the map it reads.
        channels: the map is projected to this width (1x1 conv + BN + ReLU) first.
        points: ``(n_u, n_v)`` sampling points of each half, along and across the box.
        hidden: width of the scoring MLP.
        min_half_length: each half's grid spans at least this far from the centre, as a
            fraction of the x extent (a small object's halves would otherwise fall within
            one cell, where a bilinear read barely differs).
    """

    def __init__(self, in_channels: int, channels: int = 32, points: tuple[int, int] = (2, 2), hidden: int = 64,
                 min_half_length: float = 0.0):
        super().__init__()
        self.proj = nn.Sequential(nn.Conv2d(in_channels, channels, 1, bias=False), nn.BatchNorm2d(channels),
                                  nn.ReLU(inplace=True))
        self.points = tuple(int(p) for p in points)
        self.min_half_length = float(min_half_length)
        n_points = self.points[0] * self.points[1]
        self.score = MLP(2 * n_points * channels, hidden, 1, 3)
        self.front = MLP(channels, hidden, 2, 3)  # the centre's front vector, map frame

    def front_grid(self, dtype: torch.dtype, device: torch.device) -> Tensor:
        """[P, 2] ``(u, v)`` of the front half's points in box units (u in (0, 1/2], v in (-1/2, 1/2))."""
        nu, nv = self.points
        u = (torch.arange(nu, dtype=dtype, device=device) + 0.5) / (2 * nu)
        v = (torch.arange(nv, dtype=dtype, device=device) + 0.5) / nv - 0.5
        uu, vv = torch.meshgrid(u, v, indexing="ij")
        return torch.stack([uu, vv], dim=-1).reshape(-1, 2)

    def project(self, fmap: Tensor) -> Tensor:
        """[B, in_channels, H, W] -> [B, channels, H, W]: the map the boxes are read from."""
        return self.proj(fmap)

    def _read(self, fmap: Tensor, boxes: Tensor, local: Tensor) -> Tensor:
        """Features of ``fmap`` [B, C, H, W] at box-frame points ``local`` [P, 2] of ``boxes``
        [B, Q, 5] -> [B, Q, P * C]."""
        length = boxes[..., 2:3].clamp(min=2 * self.min_half_length)  # [B, Q, 1]
        du, dv = local[:, 0] * length, local[:, 1] * boxes[..., 3:4]  # [B, Q, P]
        cos, sin = boxes[..., 4:5].cos(), boxes[..., 4:5].sin()
        x = boxes[..., 0:1] + du * cos - dv * sin
        y = boxes[..., 1:2] + du * sin + dv * cos
        grid = torch.stack([x, y], dim=-1) * 2.0 - 1.0  # [B, Q, P, 2], grid_sample's [-1, 1]
        out = F.grid_sample(fmap, grid.to(fmap.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
        b, c, q, p = out.shape  # [B, C, Q, P]
        return out.permute(0, 2, 3, 1).reshape(b, q, p * c)

    def forward(self, fmap: Tensor, boxes: Tensor) -> Tensor:
        """Turn logits [B, Q] of ``boxes`` [B, Q, 5] on the projected map ``fmap`` [B, C, H, W]
        (from :meth:`project`); > 0: turn the box by pi."""
        local = self.front_grid(boxes.dtype, boxes.device)
        front, back = self._read(fmap, boxes, local), self._read(fmap, boxes, -local)
        ends = (self.score(torch.cat([back, front], dim=-1)) - self.score(torch.cat([front, back], dim=-1)))[..., 0]
        vector = self.front(self._read(fmap, boxes, local.new_zeros(1, 2)))  # [B, Q, 2]
        facing = vector[..., 0] * boxes[..., 4].cos() + vector[..., 1] * boxes[..., 4].sin()
        return ends - facing
