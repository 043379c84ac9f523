"""The one loss assembly (DETR's ``SetCriterion``): every head's terms, ConQueR's where its
sections are on, summed with one :class:`~conquer.losses.weight_table.WeightTable`.

Detection (Voxel-DETR): per head (the encoder's proposals ``enc``, each decoder layer
``dec<i>``) a Hungarian matching (:class:`~conquer.losses.matcher.HungarianMatcher`, its own
costs), then the terms of :mod:`conquer.losses.terms`: focal class loss, box regression
(smooth L1 per the paper, L1 per the code), ``1 - GIoU`` [+ heading L1 with the code's
axis-aligned GIoU] [+ the direction with ``heading_regression = "axis"``], each normalised by
the batch's GT count. The encoder head is matched among the cells that became queries
(released code) or among all cells (``model.loss.encoder_matching``); its focal loss covers
every cell either way. The direction head also reads the GT boxes themselves
(``gt/direction``, :mod:`conquer.losses.direction`).

Denoising (``dn<i>``): each noised copy's online-decoder output must recover its GT (the same
terms with the matching fixed to the copy's GT), each negative copy's must be background,
normalised by GTs x positive groups. Query Contrast (``qc<i>``):
:func:`conquer.losses.query_contrast.query_contrast_loss` per decoder layer.

The statistics (the last layer's direction per class, ``dirstat/<class>/...`` sums) come back
beside the terms, not among them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from conquer.classes import CLASS_NAMES
from conquer.config import ModelConfig
from conquer.losses.direction import direction_stats, gt_direction_loss
from conquer.losses.matched import Matched
from conquer.losses.matcher import HungarianMatcher
from conquer.losses.query_contrast import query_contrast_loss
from conquer.losses.terms import box_loss, class_loss, direction_loss, giou_loss, heading_loss
from conquer.losses.weight_table import WeightTable
from conquer.models.gt_groups import GTGroups
from conquer.models.outputs import DenoisingOutput, HeadOutput, ModelOutput, ModelOutputError
from conquer.ops.box_coder import BoxCoder

Indices = list[tuple[torch.Tensor, torch.Tensor]]  # per sample (query indices, GT indices)


@dataclass
class LossResult:
    """What the criterion gives the trainer."""

    total: torch.Tensor  # the weighted sum, the one to backpropagate
    terms: dict[str, torch.Tensor]  # every term unweighted and detached, by its WeightTable key
    stats: dict[str, torch.Tensor]  # logging sums (``dirstat/<class>/n`` ...), no loss
    indices: dict[str, Indices]  # each head's matching (``enc``: cell indices)


class SetCriterion:
    """The losses of a detector output (see the module docstring)."""

    def __init__(self, model: ModelConfig, coder: BoxCoder):
        self.num_classes = model.num_classes
        self.w = model.loss
        self.coder = coder
        self.table = WeightTable.from_config(model)
        self.matcher = HungarianMatcher(model.matcher, model.loss, coder)
        self.denoising = model.denoising if model.denoising.enabled else None
        self.query_contrast = model.query_contrast if model.query_contrast.enabled else None

    def __call__(self, outputs: ModelOutput, targets: list[dict], num_boxes: float) -> LossResult:
        """``outputs``: the decoder layers' ``heads``, optionally the encoder proposals ``enc``
        (class-agnostic) with ``query_index``, and in training ConQueR's groups; ``num_boxes``:
        the GT count that normalises the terms (all ranks')."""
        self.check(outputs)
        num_boxes = max(float(num_boxes), 1.0)
        terms: dict[str, torch.Tensor] = {}
        indices: dict[str, Indices] = {}
        if outputs.enc is not None:
            agnostic = [{**t, "labels": torch.zeros_like(t["labels"])} for t in targets]
            indices["enc"] = self.encoder_indices(outputs.enc, agnostic, outputs.query_index)
            enc = outputs.enc
            terms.update(self.head_terms("enc", enc.logits, enc.codes, agnostic, num_boxes, indices["enc"],
                                         direction=enc))
        for i, h in enumerate(outputs.heads):
            indices[f"dec{i}"] = self.matcher(h.logits, h.codes, targets)
            terms.update(self.head_terms(f"dec{i}", h.logits, h.codes, targets, num_boxes, indices[f"dec{i}"],
                                         direction=h))
        stats: dict[str, torch.Tensor] = {}
        if self.w.heading_regression == "axis" and outputs.heads:
            last = len(outputs.heads) - 1
            stats = direction_stats(outputs.heads[last], targets, indices[f"dec{last}"],
                                    CLASS_NAMES[: self.num_classes])
            gt_loss = gt_direction_loss(outputs)
            if gt_loss is not None:
                terms["gt/direction"] = gt_loss / num_boxes
        if outputs.gt_groups is not None and self.denoising is not None:
            terms.update(self.denoising_terms(outputs.denoising, outputs.gt_groups, num_boxes))
        if outputs.gt_groups is not None and self.query_contrast is not None:
            if self.query_contrast.normaliser == "local":
                num_boxes = max(float(sum(len(t["labels"]) for t in targets)), 1.0)
            terms.update(self.query_contrast_terms(outputs, indices, num_boxes))
        total = self.table.total(terms)
        if outputs.unused is not None:
            total = total + outputs.unused
        return LossResult(total, {k: v.detach() for k, v in terms.items()}, stats, indices)

    def head_terms(self, name: str, logits: torch.Tensor, codes: torch.Tensor, targets: list[dict],
                   num_boxes: float, indices: Indices, valid: torch.Tensor | None = None,
                   direction: HeadOutput | None = None) -> dict[str, torch.Tensor]:
        """The terms of one head, keyed ``{name}/{term}``: ``logits`` [B, Q, K], ``codes`` [B, Q, 8],
        ``indices`` its matching; ``valid`` [B, Q] leaves the other rows out of the class loss
        (padding); ``direction``: the head's outputs, whose direction is trained too (with
        ``heading_regression = "axis"``)."""
        m = Matched.gather(codes, targets, indices)
        terms = {"cls": class_loss(logits, m, self.w, num_boxes, valid),
                 "bbox": box_loss(m, self.w, self.coder, num_boxes),
                 "giou": giou_loss(codes, m, self.w, self.coder, num_boxes)}
        if direction is not None and self.w.heading_regression == "axis":
            loss = direction_loss(direction, m, num_boxes)
            if loss is not None:
                terms["direction"] = loss
        if self.w.heading_weight:
            terms["heading"] = heading_loss(m, self.w, num_boxes)
        return {f"{name}/{k}": v for k, v in terms.items()}

    def encoder_indices(self, enc: HeadOutput, targets: list[dict], query_index: torch.Tensor | None) -> Indices:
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

    def denoising_terms(self, noised: DenoisingOutput, info: GTGroups, num_boxes: float) -> dict[str, torch.Tensor]:
        """The detection terms of the noised copies against their own GTs, every decoder layer (``dn<i>/...``).

        ``noised.layers``: per layer the denoising groups' outputs, rows [B, n*M] group after group;
        ``noised.negative`` [n]: which groups are negatives. A positive copy is matched to its GT; a
        negative's real slots stay in the class loss with an all-zero target (background) and out
        of the box terms (the released code: the focal loss covers every denoising slot, the box
        terms only the positives, losses.py:174-179); ``model.denoising.padding_in_class_loss``
        adds the padding slots, ``last_gt_positive`` off leaves each frame's last GT out of the
        positives. Normalised by GTs x positive groups (losses.py:178). No direction term: a
        noised copy keeps its GT's heading (+/- 0.04 turn), so its target would always be "do
        not turn" and bias the classifier.
        """
        negative = noised.negative
        m = info.num_slots
        b = info.valid.shape[0]
        device = info.valid.device
        slot_gt = torch.arange(m, device=device).repeat(len(negative))  # [n*M] GT index of each slot
        slot_neg = torch.as_tensor(negative, dtype=torch.bool, device=device).repeat_interleave(m)  # [n*M]
        valid = info.valid[:, slot_gt]  # [B, n*M] real slots: in the class loss
        pos = valid & ~slot_neg  # [B, n*M] the slots matched to their GT
        if not self.denoising.last_gt_positive:
            last = info.valid.sum(1) - 1  # [B] each frame's last GT (the real slots lead)
            pos = pos & (slot_gt[None] != last[:, None])
        if self.denoising.padding_in_class_loss:
            valid = None
        indices = [(pos[i].nonzero()[:, 0].cpu(), slot_gt[pos[i]].cpu()) for i in range(b)]  # B samples
        targets = [{"labels": info.labels[i], "codes": info.target_codes[i], "boxes": info.target_boxes[i]}
                   for i in range(b)]
        norm = num_boxes * max(len(negative) - sum(negative), 1)  # GTs x positive groups
        terms: dict[str, torch.Tensor] = {}
        for layer, out in enumerate(noised.layers):
            terms.update(self.head_terms(f"dn{layer}", out.logits, out.codes, targets, norm, indices, valid))
        return terms

    def query_contrast_terms(self, outputs: ModelOutput, indices: dict[str, Indices],
                             num_boxes: float) -> dict[str, torch.Tensor]:
        """Each decoder layer's Query Contrast term (``qc<i>``)."""
        qc, c = self.query_contrast, outputs.query_contrast
        layers = len(outputs.heads)
        terms = {}
        for layer in range(layers):
            match = indices[f"dec{layer if qc.positives == 'each_layer' else layers - 1}"]
            gt_embed = c.gt_embed[layer]
            b, _, e = gt_embed.shape
            boxes = q_boxes = None
            if qc.similarity == "giou":
                boxes = self.coder.decode(c.ema_codes[layer]).reshape(b, len(c.groups), -1, 7)
                q_boxes = self.coder.decode(outputs.heads[layer].codes)
            terms[f"qc{layer}"] = query_contrast_loss(c.query_embed[layer], gt_embed.reshape(b, len(c.groups), -1, e),
                                                      outputs.gt_groups.valid, match, qc, num_boxes, boxes, q_boxes)
        return terms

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
        if outputs.gt_groups is None:
            return  # no GTs in the batch: no groups, only the detection losses
        if self.denoising is not None:
            outputs.require("denoising", "model.denoising.enabled: the denoising groups' predictions")
        if self.query_contrast is not None:
            outputs.require("query_contrast", "model.query_contrast.enabled: the Query Contrast's embeddings")


def build_criterion(model: ModelConfig, coder: BoxCoder) -> SetCriterion:
    """The criterion of a model config: Voxel-DETR's terms, and ConQueR's where its sections are on."""
    return SetCriterion(model, coder)
