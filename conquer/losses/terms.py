"""The loss terms of one prediction head, each a named function of the head's outputs and its
matching (DETR's ``loss_labels`` / ``loss_boxes``): unweighted, each normalised by the GT
count it is given. The weights are :class:`conquer.losses.weight_table.WeightTable`'s.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from conquer.config import LossConfig
from conquer.losses.direction import matched_direction_loss
from conquer.losses.matched import Matched
from conquer.losses.matcher import heading_vector, regression_vector
from conquer.models.outputs import HeadOutput
from conquer.ops.box_coder import BoxCoder
from conquer.ops.giou import giou_3d


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Element-wise focal loss (RetinaNet); written here because torchvision is not a dependency."""
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * loss


def class_loss(logits: torch.Tensor, m: Matched, cfg: LossConfig, num_boxes: float,
               valid: torch.Tensor | None = None) -> torch.Tensor:
    """Focal loss over every row and class of ``logits`` [B, Q, K], the matched pairs' classes
    the positives; ``valid`` [B, Q] leaves the other rows out (padding)."""
    onehot = torch.zeros_like(logits)
    onehot[m.b_idx, m.q_idx, m.labels] = 1.0
    focal = sigmoid_focal_loss(logits, onehot, cfg.focal_alpha, cfg.focal_gamma)
    if valid is not None:
        focal = focal * valid[..., None].to(focal)
    return focal.sum() / num_boxes


def box_loss(m: Matched, cfg: LossConfig, coder: BoxCoder, num_boxes: float) -> torch.Tensor:
    """L1 / smooth L1 between the matched codes' regression vectors (``model.loss.box_loss``)."""
    src_v, tgt_v = regression_vector(m.src, cfg, coder), regression_vector(m.tgt, cfg, coder)
    if cfg.box_loss == "smooth_l1":
        box = F.smooth_l1_loss(src_v, tgt_v, reduction="sum", beta=cfg.smooth_l1_beta)
    else:
        box = F.l1_loss(src_v, tgt_v, reduction="sum")
    return box / num_boxes


def giou_loss(codes: torch.Tensor, m: Matched, cfg: LossConfig, coder: BoxCoder, num_boxes: float) -> torch.Tensor:
    """``1 - GIoU`` of the matched boxes (``model.loss.giou_mode``); 0 in the graph of ``codes`` without pairs."""
    if not len(m.src):
        return codes.sum() * 0.0
    giou, _ = giou_3d(coder.decode(m.src), m.tgt_boxes, cfg.giou_mode)
    return (1 - giou).sum() / num_boxes


def heading_loss(m: Matched, cfg: LossConfig, num_boxes: float) -> torch.Tensor:
    """L1 between the matched headings (the released code's "rad" term, with the axis-aligned GIoU)."""
    return F.l1_loss(heading_vector(m.src[:, 6:8], cfg), heading_vector(m.tgt[:, 6:8], cfg),
                     reduction="sum") / num_boxes


def direction_loss(head: HeadOutput, m: Matched, num_boxes: float) -> torch.Tensor | None:
    """The matched queries' direction BCE / heading cross-entropy, or None when the head gives no direction."""
    loss = matched_direction_loss(head, m)
    return None if loss is None else loss / num_boxes
