"""How a prediction head refines its reference boxes: centre and size in inverse-sigmoid space
(Deformable DETR), the heading as a rotation (ours) or as the released code's one sigmoid code."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from conquer.ops.box_coder import code_heading, inverse_sigmoid, sigmoid_heading_code


def heading_code(codes: Tensor) -> Tensor:
    """The released code's one heading code [...] of codes [..., 8]."""
    return sigmoid_heading_code(codes[..., 6], codes[..., 7])


def box_input(codes: Tensor, sigmoid_heading: bool) -> Tensor:
    """What the box MLPs and the Query Contrast read of box codes [..., 8]: the codes, or
    (``sigmoid_heading``, the released code) the 6 box codes and the one heading code [..., 7]."""
    if not sigmoid_heading:
        return codes
    return torch.cat([codes[..., :6], heading_code(codes)[..., None]], dim=-1)


def refine(ref: Tensor, delta: Tensor, sigmoid_heading: bool = False) -> Tensor:
    """Apply predicted deltas to reference codes.

    Centre and size are refined in inverse-sigmoid space (Deformable DETR). The heading is
    refined as a rotation, ``angle(ref) + delta[6]``, and re-encoded as (sin, cos): adding
    deltas to (sin, cos) and renormalising passes near the origin when a heading flips by
    ~pi, where its gradient (1 / norm) explodes -- seen as growing gradient norms and
    collapsing boxes when overfitting one scene. ``sigmoid_heading`` (the released code,
    heads.py:78): the heading code refined in inverse-sigmoid space like the others, which
    saturates near +/- pi. ``delta[7]`` is not a code delta: it is the direction logit (see
    :class:`PredictionHead`).
    """
    box = (inverse_sigmoid(ref[..., :6]) + delta[..., :6]).sigmoid()
    if sigmoid_heading:
        angle = (inverse_sigmoid(heading_code(ref)) + delta[..., 6]).sigmoid() * (2 * math.pi) - math.pi
    else:
        angle = code_heading(ref) + delta[..., 6]
    return torch.cat([box, angle.sin()[..., None], angle.cos()[..., None]], dim=-1)
