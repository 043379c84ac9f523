"""ConQueR's criterion: Voxel-DETR's detection losses, plus the denoising and the Query
Contrast on the noised GT groups, each where its config section is on.

Denoising: each noised copy's online-decoder output must recover its GT (the detection
losses with the matching fixed to the copy's GT), each negative copy's must be background
(``model.denoising.negative_groups``), normalised by GTs x positive groups, each term
weighted by its ``model.denoising`` weight (1 each: the released code). The Query Contrast
loss is :func:`conquer.losses.query_contrast.query_contrast_loss`.
"""

from __future__ import annotations

import torch

from conquer.config import DenoisingConfig, ModelConfig, QueryContrastConfig
from conquer.losses.detection import DetectionCriterion
from conquer.losses.query_contrast import query_contrast_loss
from conquer.models.gt_groups import GTGroups
from conquer.models.outputs import DenoisingOutput, ModelOutput
from conquer.ops.box_coder import BoxCoder


class ConQueRCriterion(DetectionCriterion):
    """Voxel-DETR's losses on the queries, plus ConQueR's on the GT groups: the denoising
    (``model.denoising``) and the Query Contrast (``model.query_contrast``), each where on."""

    def __init__(self, model: ModelConfig, coder: BoxCoder):
        super().__init__(model.num_classes, model.loss, coder)
        self.dn: DenoisingConfig | None = model.denoising if model.denoising.enabled else None
        self.qc: QueryContrastConfig | None = model.query_contrast if model.query_contrast.enabled else None

    def check(self, outputs: ModelOutput) -> None:
        super().check(outputs)
        if outputs.gt_groups is None:
            return  # no GTs in the batch: no groups, only the detection losses
        if self.dn is not None:
            outputs.require("denoising", "model.denoising.enabled: the denoising groups' predictions")
        if self.qc is not None:
            outputs.require("contrast", "model.query_contrast.enabled: the contrast's embeddings")

    def __call__(self, outputs: ModelOutput, targets: list[dict], num_boxes: float) -> tuple[torch.Tensor, dict, dict]:
        total, parts, indices = super().__call__(outputs, targets, num_boxes)
        if outputs.gt_groups is None:
            return total, parts, indices
        num_boxes = max(float(num_boxes), 1.0)
        if self.dn is not None:
            dn_total, dn_parts = self.denoising(outputs.denoising, outputs.gt_groups, num_boxes)
            total = total + dn_total
            parts.update(dn_parts)
        if self.qc is not None:
            if self.qc.normaliser == "local":
                num_boxes = max(float(sum(len(t["labels"]) for t in targets)), 1.0)
            terms, qc_parts = self.query_contrast(outputs, indices, num_boxes)
            for term in terms:  # layer by layer into the total (the sum's order kept)
                total = total + term
            parts.update(qc_parts)
        return total, parts, indices

    def query_contrast(self, outputs: ModelOutput, indices: dict,
                       num_boxes: float) -> tuple[list[torch.Tensor], dict]:
        """The weighted Query Contrast of each decoder layer, and each layer's unweighted term (``qc{layer}``)."""
        qc, c = self.qc, outputs.contrast
        info = outputs.gt_groups
        layers = len(outputs.heads)
        terms, parts = [], {}
        for layer in range(layers):
            match = indices[f"dec{layer if qc.positives == 'each_layer' else layers - 1}"]
            gt_embed = c.gt_embed[layer]
            b, _, e = gt_embed.shape
            boxes = q_boxes = None
            if qc.similarity == "giou":
                boxes = self.coder.decode(c.ema_codes[layer]).reshape(b, len(c.groups), -1, 7)
                q_boxes = self.coder.decode(outputs.heads[layer].codes)
            loss = query_contrast_loss(c.query_embed[layer], gt_embed.reshape(b, len(c.groups), -1, e),
                                       info.valid, match, qc, num_boxes, boxes, q_boxes)
            terms.append(qc.weight * loss)
            parts[f"qc{layer}"] = loss.detach()
        return terms, parts

    def denoising(self, dn: DenoisingOutput, info: GTGroups, num_boxes: float) -> tuple[torch.Tensor, dict]:
        """Weighted detection losses of the noised copies against their own GTs, every decoder layer.

        ``dn.layers``: per layer the denoising groups' outputs, rows [B, n*M] group after group;
        ``dn.negative`` [n]: which groups are negatives. A positive copy is matched to its GT; a
        negative's real slots stay in the class loss with an all-zero target (background) and out
        of the box terms (the released code: the focal loss covers every denoising slot, the box
        terms only the positives, losses.py:174-179); ``model.denoising.padding_in_class_loss``
        adds the padding slots, ``last_gt_positive`` off leaves each frame's last GT out of the
        positives. Normalised by GTs x positive groups (losses.py:178).
        """
        negative = dn.negative
        m = info.num_slots
        b = info.valid.shape[0]
        device = info.valid.device
        slot_gt = torch.arange(m, device=device).repeat(len(negative))  # [n*M] GT index of each slot
        slot_neg = torch.as_tensor(negative, dtype=torch.bool, device=device).repeat_interleave(m)  # [n*M]
        valid = info.valid[:, slot_gt]  # [B, n*M] real slots: in the class loss
        pos = valid & ~slot_neg  # [B, n*M] the slots matched to their GT
        if not self.dn.last_gt_positive:
            last = info.valid.sum(1) - 1  # [B] each frame's last GT (the real slots lead)
            pos = pos & (slot_gt[None] != last[:, None])
        if self.dn.padding_in_class_loss:
            valid = None
        indices = [(pos[i].nonzero()[:, 0].cpu(), slot_gt[pos[i]].cpu()) for i in range(b)]  # B samples
        targets = [{"labels": info.labels[i], "codes": info.target_codes[i], "boxes": info.target_boxes[i]}
                   for i in range(b)]
        num_positive_groups = max(len(negative) - sum(negative), 1)
        weights = self.dn.weights()
        total, parts = 0.0, {}
        for layer, out in enumerate(dn.layers):
            # No direction loss: a noised copy keeps its GT's heading (+/- 0.04 turn), so its
            # target would always be "do not turn" and bias the classifier.
            losses, _ = self.head_loss(out.logits, out.codes, targets, num_boxes * num_positive_groups, indices,
                                       valid)
            total = total + self.weighted(losses, weights)
            parts.update({f"dn{layer}/{k}": v.detach() for k, v in losses.items()})
        return total, parts


def build_criterion(model: ModelConfig, coder: BoxCoder) -> DetectionCriterion:
    """Voxel-DETR's criterion, or ConQueR's where its denoising or Query Contrast is on."""
    if model.uses_gt_groups:
        return ConQueRCriterion(model, coder)
    return DetectionCriterion(model.num_classes, model.loss, coder)
