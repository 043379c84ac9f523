"""Detection losses at every head (encoder proposals, each decoder layer), DETR style.

Per head: Hungarian matching, then ``w_cls * focal + w_bbox * box regression
(smooth L1 per the paper, L1 per the code) + w_giou * (1 - GIoU)`` [+ heading L1 with the
code's axis-aligned GIoU], each normalised by the number of GTs in the batch. The
encoder head is matched among the cells that became queries (released code) or among all
cells (``model.loss.encoder_matching``); its focal loss covers every cell either way.

With a direction (``heading_regression = "axis"``) each head's matched queries learn which
way their box faces, the model's direction head also on the GT boxes themselves
(``direction_gt_weight``; :mod:`conquer.losses.direction`). The last layer's direction
statistics per class go into the parts as sums (``dirstat/<class>/...``), for the trainer
to average over its logging window.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from conquer.classes import CLASS_NAMES
from conquer.config import LossConfig
from conquer.losses.direction import direction_stats, gt_direction_loss, matched_direction_loss
from conquer.losses.matcher import HungarianMatcher, heading_vector, regression_vector
from conquer.models.outputs import HeadOutput, ModelOutput, ModelOutputError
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


class DetectionCriterion:
    """Losses of all heads of a Voxel-DETR output; also returns each head's matching."""

    def __init__(self, num_classes: int, weights: LossConfig, coder: BoxCoder):
        self.num_classes = num_classes
        self.w = weights
        self.coder = coder
        self.matcher = HungarianMatcher(weights, coder)

    def head_loss(self, logits: torch.Tensor, codes: torch.Tensor, targets: list[dict], num_boxes: float,
                  indices=None, valid: torch.Tensor | None = None,
                  direction: HeadOutput | None = None) -> tuple[dict[str, torch.Tensor], list]:
        """Losses of one head: ``logits`` [B, Q, K], ``codes`` [B, Q, 8]; ``indices`` skips the
        matching, ``valid`` [B, Q] leaves the other rows out of the class loss (padding);
        ``direction`` the head's outputs, whose turn logits (``direction``) or heading scores
        (``heading_scores``) are trained when ``heading_regression = "axis"``."""
        if indices is None:
            indices = self.matcher(logits, codes, targets)
        b_idx = torch.cat([torch.full_like(q, b) for b, (q, _) in enumerate(indices)])
        q_idx = torch.cat([q for q, _ in indices])
        onehot = torch.zeros_like(logits)
        labels = torch.cat([t["labels"][g] for t, (_, g) in zip(targets, indices)]).to(logits.device)
        onehot[b_idx, q_idx, labels] = 1.0
        focal = sigmoid_focal_loss(logits, onehot, self.w.focal_alpha, self.w.focal_gamma)
        if valid is not None:
            focal = focal * valid[..., None].to(focal)
        loss_cls = focal.sum() / num_boxes
        src = codes[b_idx, q_idx]
        tgt = torch.cat([t["codes"][g] for t, (_, g) in zip(targets, indices)]).to(src)
        src_v, tgt_v = regression_vector(src, self.w, self.coder), regression_vector(tgt, self.w, self.coder)
        if self.w.box_loss == "smooth_l1":
            box = F.smooth_l1_loss(src_v, tgt_v, reduction="sum", beta=self.w.smooth_l1_beta)
        else:
            box = F.l1_loss(src_v, tgt_v, reduction="sum")
        tgt_boxes = torch.cat([t["boxes"][g] for t, (_, g) in zip(targets, indices)]).to(src)
        if len(src):
            giou, _ = giou_3d(self.coder.decode(src), tgt_boxes, self.w.giou_mode)
            loss_giou = (1 - giou).sum() / num_boxes
        else:
            loss_giou = codes.sum() * 0.0
        losses = {"cls": loss_cls, "bbox": box / num_boxes, "giou": loss_giou}
        if self.w.heading_regression == "axis" and direction is not None:
            loss = matched_direction_loss(direction, src, tgt, b_idx, q_idx)
            if loss is not None:
                losses["direction"] = loss / num_boxes
        if self.w.heading_weight:
            losses["heading"] = F.l1_loss(heading_vector(src[:, 6:8], self.w), heading_vector(tgt[:, 6:8], self.w),
                                          reduction="sum") / num_boxes
        return losses, indices

    def encoder_indices(self, enc: HeadOutput, targets: list[dict],
                        query_index: torch.Tensor | None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The encoder head's matching, per sample ``(cell indices, GT indices)``.

        ``enc``: ``logits`` [B, H*W, 1], ``codes`` [B, H*W, 8]; ``query_index`` [B, k]: the
        cells that became queries. With ``encoder_matching = "topk"`` only those cells are
        candidates (the released code gathers them before its matcher and box loss);
        ``encoder_positives`` > 1 gives each GT that many of the candidates.
        """
        logits, codes = enc.logits.detach(), enc.codes.detach()
        top = None
        if self.w.encoder_matching == "topk":
            if query_index is None:
                raise ValueError("model.loss.encoder_matching = 'topk' needs the forward's query_index")
            top = query_index.detach()
            logits = torch.gather(logits, 1, top[..., None].expand(-1, -1, logits.shape[-1]))
            codes = torch.gather(codes, 1, top[..., None].expand(-1, -1, codes.shape[-1]))
        if self.w.encoder_positives > 1:
            idx = self.matcher.one_to_many(logits, codes, targets, self.w.encoder_positives)
        else:
            idx = self.matcher(logits, codes, targets)
        if top is None:
            return idx
        top = top.cpu()  # the matcher's indices are on the CPU
        return [(top[b][q], g) for b, (q, g) in enumerate(idx)]

    def weighted(self, losses: dict[str, torch.Tensor], weights: dict[str, float] | None = None) -> torch.Tensor:
        """The weighted sum of loss terms: by default with the detection loss's weights (``model.loss``)."""
        w = self.w.weights() if weights is None else weights
        return sum(w[k] * v for k, v in losses.items())

    def check(self, outputs: ModelOutput) -> None:
        """What these losses read is in ``outputs``: else one error naming the missing field."""
        outputs.require("heads", "the decoder layers' predictions")
        if outputs.enc is not None and self.w.encoder_matching == "topk":
            outputs.require("query_index", "model.loss.encoder_matching = 'topk' matches among the cells that "
                            "became queries")
        if self.w.heading_regression == "axis" and outputs.heads:
            last = outputs.heads[-1]
            if last.direction is None and last.heading_scores is None:
                raise ModelOutputError("model output lacks heads[-1].direction (model.loss.heading_regression = "
                                       "'axis' trains a direction, or heading_scores: the points head)")

    def __call__(self, outputs: ModelOutput, targets: list[dict], num_boxes: float) -> tuple[torch.Tensor, dict, dict]:
        """Total loss, per-head loss parts (``{head}/{part}``), and per-head matched indices.

        ``outputs``: the decoder layers' ``heads`` and optionally the encoder proposals ``enc``
        (class-agnostic, one class) with ``query_index`` (the cells that became queries).
        ``indices["enc"]`` are cell indices.
        """
        self.check(outputs)
        num_boxes = max(float(num_boxes), 1.0)
        parts: dict[str, torch.Tensor] = {}
        indices: dict[str, list] = {}
        total = 0.0
        heads = {f"dec{i}": h for i, h in enumerate(outputs.heads)}
        if outputs.enc is not None:
            agnostic = [{**t, "labels": torch.zeros_like(t["labels"])} for t in targets]
            enc = outputs.enc
            enc_idx = self.encoder_indices(enc, agnostic, outputs.query_index)
            losses, idx = self.head_loss(enc.logits, enc.codes, agnostic, num_boxes, enc_idx, direction=enc)
            total = total + self.weighted(losses)
            parts.update({f"enc/{k}": v.detach() for k, v in losses.items()})
            indices["enc"] = idx
        for name, h in heads.items():
            losses, idx = self.head_loss(h.logits, h.codes, targets, num_boxes, direction=h)
            total = total + self.weighted(losses)
            parts.update({f"{name}/{k}": v.detach() for k, v in losses.items()})
            indices[name] = idx
        if self.w.heading_regression == "axis" and heads:
            last = len(heads) - 1
            parts.update(direction_stats(heads[f"dec{last}"], targets, indices[f"dec{last}"],
                                         CLASS_NAMES[: self.num_classes]))
            gt_loss = gt_direction_loss(outputs)
            if gt_loss is not None:
                total = total + self.w.direction_gt_weight * gt_loss / num_boxes
                parts["gt/direction"] = (gt_loss / num_boxes).detach()
        return total, parts, indices
