"""Box coding for the detector: metric 7-DoF boxes <-> codes normalised to the point range.

A code is 8 numbers ``(cx, cy, cz, l, w, h, sin, cos)``: the centre normalised to [0, 1]
over the point range, the size as a fraction of the range extent, and the heading as
(sin, cos). The z range may be other than the point range's (the released code codes z
and height over [-10, 10] m whatever the range). The network predicts the first six
through a sigmoid (iterative refinement happens in inverse-sigmoid space, as Deformable
DETR) and the last two unconstrained, so every decoded box is valid: positive size, centre
inside the range, a heading from ``atan2`` whatever the raw values.
"""

from __future__ import annotations

import math

import torch

CODE_SIZE = 8
#: Smallest size fraction a decoded box can have (keeps sizes strictly positive).
MIN_SIZE = 1e-4


class BoxCoder:
    """Encode / decode boxes for one point range ``(x0, y0, z0, x1, y1, z1)``; ``z_range``
    ``(z0, z1)`` replaces the range's z extent in the codes."""

    def __init__(self, point_cloud_range: tuple[float, ...], z_range: tuple[float, float] | None = None):
        r = list(point_cloud_range)
        if z_range is not None:
            r[2], r[5] = z_range
        r = torch.tensor(r, dtype=torch.float64)
        self.lo = r[:3]
        self.extent = r[3:] - r[:3]

    def _stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.lo.to(like), self.extent.to(like)

    def encode(self, boxes: torch.Tensor) -> torch.Tensor:
        """[..., 7] metric boxes -> [..., 8] codes."""
        lo, ext = self._stats(boxes)
        centre = (boxes[..., 0:3] - lo) / ext
        size = boxes[..., 3:6] / ext
        return torch.cat([centre, size, torch.sin(boxes[..., 6:7]), torch.cos(boxes[..., 6:7])], dim=-1)

    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """[..., 8] codes -> [..., 7] metric boxes (sizes clamped positive)."""
        lo, ext = self._stats(codes)
        centre = codes[..., 0:3] * ext + lo
        size = codes[..., 3:6].clamp(min=MIN_SIZE) * ext
        heading = torch.atan2(codes[..., 6:7], codes[..., 7:8])
        return torch.cat([centre, size, heading], dim=-1)

    def bev_reference(self, codes: torch.Tensor) -> torch.Tensor:
        """[..., 8] codes -> [..., 5] BoxAttention reference boxes (cx, cy, w_x, h_y, angle), BEV-normalised.

        ``w_x`` / ``h_y`` are the box length / width as fractions of the x / y extents; the
        angle is the heading (the feature map's x axis is the point cloud's x axis).
        """
        return torch.stack([codes[..., 0], codes[..., 1], codes[..., 3], codes[..., 4], code_heading(codes)], dim=-1)


def code_heading(codes: torch.Tensor) -> torch.Tensor:
    """The heading [...] of box codes [..., 8] (from their sin, cos)."""
    return torch.atan2(codes[..., 6], codes[..., 7])


def sigmoid_heading_code(sin: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    """The released code's one heading code, (heading + pi) / 2 pi in [0, 1], of a heading's
    sin and cos (EFG box_coder.py:65-69): one number, discontinuous where the heading wraps at +/- pi."""
    return (torch.atan2(sin, cos) + math.pi) / (2 * math.pi)


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """logit(x) with clamping, for refinement in sigmoid space."""
    x = x.clamp(min=0.0, max=1.0)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def best_heading(heading: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """The best of ``J`` candidate headings ``heading + 2 pi j / J`` [...] by their ``scores``
    [..., J] (:mod:`conquer.models.direction_points`), wrapped to [-pi, pi)."""
    return wrap_angle(heading + scores.argmax(dim=-1).to(heading) * (2 * math.pi / scores.shape[-1]))


def heading_bin(box_heading: torch.Tensor, gt_heading: torch.Tensor, bins: int) -> torch.Tensor:
    """The candidate around ``box_heading`` nearest ``gt_heading`` (int64): what the scores should pick."""
    step = 2 * math.pi / bins
    return torch.round(torch.remainder(gt_heading - box_heading, 2 * math.pi) / step).long() % bins
