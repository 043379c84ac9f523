"""The direction's losses and statistics (``heading_regression = "axis"``): which way a box faces.

A head gives either a turn logit per box (the box MLP's slot, or the "ends" head: > 0 turns
the box by pi; BCE against whether the GT points the other way) or, the "points" head,
scores of candidate headings (cross-entropy, the target the candidate nearest the GT's
heading). Both learn on the queries matched to a GT; the model's own heads also on the GT
boxes (``direction_gt`` / ``heading_gt``, weighted by ``direction_gt_weight``). The per-class statistics are sums for a
logging window (:mod:`conquer.train.direction_log`): matched queries, their BCE (logits
only), how many face the right way, and the APH weight (1 - |heading error| / pi) of the
heading the head gives them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from conquer.losses.matched import Matched
from conquer.losses.matcher import direction_target
from conquer.models.outputs import HeadOutput, ModelOutput
from conquer.ops.box_coder import best_heading, code_heading, heading_bin, wrap_angle


def matched_direction_loss(head: HeadOutput, m: Matched) -> torch.Tensor | None:
    """Summed direction loss of the matched queries ``m``, or None when the head gives no direction."""
    src, tgt, b_idx, q_idx = m.src, m.tgt, m.b_idx, m.q_idx
    if head.heading_scores is not None:
        scores = head.heading_scores[b_idx, q_idx]
        target = heading_bin(code_heading(src.detach()), code_heading(tgt), scores.shape[-1])
        return F.cross_entropy(scores, target, reduction="sum")
    if head.direction is not None:
        flip = direction_target(src[:, 6:8].detach(), tgt[:, 6:8])
        return F.binary_cross_entropy_with_logits(head.direction[b_idx, q_idx], flip, reduction="sum")
    return None


def gt_direction_loss(outputs: ModelOutput) -> torch.Tensor | None:
    """Summed direction loss of the GT boxes themselves, or None when the model gives none."""
    if outputs.heading_gt is not None:
        g = outputs.heading_gt
        return F.cross_entropy(g.scores[g.valid], g.target[g.valid], reduction="sum")
    if outputs.direction_gt is not None:
        d = outputs.direction_gt
        # A GT box never needs turning: its target is 0 (balanced: the "ends" head is antisymmetric).
        return F.softplus(d.logits[d.valid]).sum()
    return None


def direction_stats(head: HeadOutput, targets: list[dict], indices: list, class_names: tuple[str, ...]) -> dict:
    """Per class of the matched queries of one head: ``dirstat/<class>/n``, ``/correct`` (facing
    within 90 degrees of the GT), ``/aph`` (summed APH weights) and, for turn logits, ``/bce``."""
    m = Matched.gather(head.codes.detach(), targets, indices)
    if len(m.q_idx) == 0:
        return {}
    b_idx, q_idx, labels, src, tgt = m.b_idx, m.q_idx, m.labels, m.src, m.tgt
    heading = code_heading(src)
    sums: dict[str, torch.Tensor] = {}
    if head.heading_scores is not None:
        heading = best_heading(heading, head.heading_scores[b_idx, q_idx].detach())
    elif head.direction is not None:
        logit = head.direction[b_idx, q_idx].detach()
        heading = heading + (logit > 0).to(heading) * math.pi
        sums["bce"] = F.binary_cross_entropy_with_logits(logit, direction_target(src[:, 6:8], tgt[:, 6:8]),
                                                         reduction="none")
    else:
        return {}
    error = wrap_angle(heading - code_heading(tgt))
    sums["correct"] = (error.cos() > 0).to(error)
    sums["aph"] = 1 - error.abs() / math.pi
    out = {}
    for k, name in enumerate(class_names):
        sel = labels == k
        if sel.any():
            out[f"dirstat/{name}/n"] = sel.sum().to(error)
            out.update({f"dirstat/{name}/{key}": v[sel].sum() for key, v in sums.items()})
    return out
