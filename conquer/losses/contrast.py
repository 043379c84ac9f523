"""ConQueR's losses on top of the detection losses: Query Contrast (InfoNCE) and denoising.

Query Contrast, for GT ``i`` of a scene matched to query ``j`` (the paper's equation)::

    L_QC(i) = - sum_t log( exp(s(b_i^t, g(q_j)) / tau) / sum_k exp(s(b_i^t, g(q_k)) / tau) )

``b_i^t`` the EMA decoder's embedding of the ``t``-th noised copy of GT ``i``, ``q_k``
the online decoder's query embeddings, ``s`` the cosine similarity; at every decoder
layer, normalised by the number of GTs, weighted by ``contrast.weight``. Switches (see
:class:`~conquer.config.ContrastConfig`): positives from each layer's own Hungarian
match or the last layer's; negatives all other queries or only the unmatched ones; sum or
mean over ``t``; similarity cosine, GIoU of the boxes, or ``kd_mse`` (MSE to the
positive's embedding, no negatives).

Denoising: each noised copy's online-decoder output must recover its GT (the detection
losses with the matching fixed to the copy's GT), each negative copy's must be background
(``dn_negatives``), normalised by GTs x positive groups, the terms weighted 1 each (the
released code) or as the detection loss (``dn_weights``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from conquer.config import ContrastConfig, LossConfig
from conquer.losses.detection import DetectionCriterion
from conquer.ops.box_coder import BoxCoder
from conquer.ops.giou import pairwise_giou_3d


def info_nce(sim: torch.Tensor, positive: torch.Tensor, allowed: torch.Tensor, tau: float) -> torch.Tensor:
    """Per row ``-log softmax(sim / tau)[positive]`` over the allowed columns.

    Args:
        sim: [..., K] similarities of one GT copy to K queries.
        positive: [...] the positive column (must be allowed).
        allowed: [..., K] bool, the columns in the denominator.
    """
    logits = (sim / tau).masked_fill(~allowed, float("-inf"))
    pos = logits.gather(-1, positive[..., None])[..., 0]
    return torch.logsumexp(logits, dim=-1) - pos


def matched_query(indices: list[tuple[torch.Tensor, torch.Tensor]], slots: int, num_queries: int,
                  device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample matching -> (``pos`` [B, M]: the query matched to GT m, -1 if none;
    ``matched`` [B, Q] bool: queries matched to any GT)."""
    b = len(indices)
    pos = torch.full((b, slots), -1, dtype=torch.long, device=device)
    matched = torch.zeros(b, num_queries, dtype=torch.bool, device=device)
    for i, (q, g) in enumerate(indices):  # B samples
        pos[i, g.to(device)] = q.to(device)
        matched[i, q.to(device)] = True
    return pos, matched


def similarity(kind: str, gt_embed: torch.Tensor, query_embed: torch.Tensor, gt_boxes: torch.Tensor | None = None,
               query_boxes: torch.Tensor | None = None) -> torch.Tensor:
    """[B, G, E] x [B, Q, E] -> [B, G, Q]: cosine of the embeddings, or GIoU of the boxes
    ([B, G, 7] x [B, Q, 7], rotated)."""
    if kind == "cos":
        return torch.einsum("bge,bqe->bgq", F.normalize(gt_embed, dim=-1), F.normalize(query_embed, dim=-1))
    if kind == "giou":
        return torch.stack([pairwise_giou_3d(g, q) for g, q in zip(gt_boxes, query_boxes)])  # B samples
    raise ValueError(f"no similarity matrix for {kind!r}")


def contrast_loss(query_embed: torch.Tensor, gt_embed: torch.Tensor, valid: torch.Tensor,
                  indices: list[tuple[torch.Tensor, torch.Tensor]], cfg: ContrastConfig, num_boxes: float,
                  gt_boxes: torch.Tensor | None = None, query_boxes: torch.Tensor | None = None) -> torch.Tensor:
    """Query Contrast of one decoder layer.

    Args:
        query_embed: [B, Q, E] (projected) query embeddings.
        gt_embed: [B, n, M, E] embeddings of ``n`` copies of every GT slot.
        valid: [B, M] real GT slots (the rest is padding).
        indices: per sample (query indices, GT indices) of the Hungarian match used.
        gt_boxes / query_boxes: [B, n, M, 7] / [B, Q, 7] metric boxes (``giou`` similarity).
    """
    b, n, m, e = gt_embed.shape
    q = query_embed.shape[1]
    pos, matched = matched_query(indices, m, q, query_embed.device)
    use = valid & (pos >= 0)  # [B, M]
    pos_c = pos.clamp(min=0)
    if cfg.similarity == "kd_mse":
        target = gt_embed.detach()
        positive = torch.gather(query_embed, 1, pos_c[..., None].expand(b, m, e))  # [B, M, E]
        per_copy = ((positive[:, None] - target) ** 2).mean(-1)  # [B, n, M]
    else:
        sim = similarity(cfg.similarity, gt_embed.reshape(b, n * m, e), query_embed,
                         None if gt_boxes is None else gt_boxes.reshape(b, n * m, 7), query_boxes)
        sim = sim.reshape(b, n, m, q)
        cols = torch.arange(q, device=sim.device)
        is_pos = cols[None, None, :] == pos_c[..., None]  # [B, M, Q]
        allowed = is_pos | ~matched[:, None, :] if cfg.negatives == "unmatched" else torch.ones_like(is_pos)
        per_copy = info_nce(sim, pos_c[:, None].expand(b, n, m), allowed[:, None].expand(b, n, m, q), cfg.tau)
    per_copy = per_copy * use[:, None].to(per_copy)
    per_gt = per_copy.sum(1) if cfg.group_reduction == "sum" else per_copy.mean(1)
    return per_gt.sum() / num_boxes


class QueryContrastCriterion(DetectionCriterion):
    """Voxel-DETR's losses on the queries, plus denoising and Query Contrast on the groups."""

    def __init__(self, num_classes: int, weights: LossConfig, coder: BoxCoder, contrast: ContrastConfig):
        super().__init__(num_classes, weights, coder)
        self.c = contrast

    def __call__(self, outputs: dict, targets: list[dict], num_boxes: float) -> tuple[torch.Tensor, dict, dict]:
        total, parts, indices = super().__call__(outputs, targets, num_boxes)
        groups = outputs.get("groups")
        if groups is None:
            return total, parts, indices
        num_boxes = max(float(num_boxes), 1.0)
        layers = len(outputs["heads"])
        info = groups["info"]
        if groups["online"] is not None:
            dn_total, dn_parts = self.denoising(groups["online"], info, groups["dn_negative"], num_boxes)
            total = total + self.c.denoising_weight * dn_total
            parts.update(dn_parts)
        if "query_embed" in groups:
            cg = groups["contrast_groups"]
            for layer in range(layers):
                match = indices[f"dec{layer if self.c.positives == 'each_layer' else layers - 1}"]
                gt_embed = groups["gt_embed"][layer]
                b, _, e = gt_embed.shape
                boxes = q_boxes = None
                if self.c.similarity == "giou":
                    boxes = self.coder.decode(groups["ema_codes"][layer]).reshape(b, len(cg), -1, 7)
                    q_boxes = self.coder.decode(outputs["heads"][layer]["codes"])
                loss = contrast_loss(groups["query_embed"][layer], gt_embed.reshape(b, len(cg), -1, e), info.valid,
                                     match, self.c, num_boxes, boxes, q_boxes)
                total = total + self.c.weight * loss
                parts[f"qc{layer}"] = loss.detach()
        return total, parts, indices

    def denoising(self, online: list[dict], info, negative: list[bool], num_boxes: float) -> tuple[torch.Tensor, dict]:
        """Detection losses of the noised copies against their own GTs, every decoder layer.

        ``online``: per layer the denoising groups' outputs, ``logits`` [B, n*M, K] and
        ``codes`` [B, n*M, 8], group after group; ``negative`` [n]: which groups are
        negatives. A positive copy is matched to its GT; a negative's real slots stay in the
        class loss with an all-zero target (background) and out of the box terms (the
        released code: the focal loss covers every denoising slot, the box terms only the
        positives, losses.py:174-179). Normalised by GTs x positive groups (losses.py:178).
        """
        m = info.num_slots
        b = info.valid.shape[0]
        device = info.valid.device
        slot_gt = torch.arange(m, device=device).repeat(len(negative))  # [n*M] GT index of each slot
        slot_neg = torch.as_tensor(negative, dtype=torch.bool, device=device).repeat_interleave(m)  # [n*M]
        valid = info.valid[:, slot_gt]  # [B, n*M] real slots: in the class loss
        pos = valid & ~slot_neg  # [B, n*M] the slots matched to their GT
        indices = [(pos[i].nonzero()[:, 0].cpu(), slot_gt[pos[i]].cpu()) for i in range(b)]  # B samples
        targets = [{"labels": info.labels[i], "codes": info.target_codes[i], "boxes": info.target_boxes[i]}
                   for i in range(b)]
        num_positive_groups = max(len(negative) - sum(negative), 1)
        total, parts = 0.0, {}
        for layer, out in enumerate(online):
            # No direction loss: a noised copy keeps its GT's heading (+/- 0.04 turn), so its
            # target would always be "do not turn" and bias the classifier.
            losses, _ = self.head_loss(out["logits"], out["codes"], targets, num_boxes * num_positive_groups, indices,
                                       valid)
            total = total + (sum(losses.values()) if self.c.dn_weights == "ones" else self.weighted(losses))
            parts.update({f"dn{layer}/{k}": v.detach() for k, v in losses.items()})
        return total, parts


def build_criterion(num_classes: int, loss: LossConfig, coder: BoxCoder,
                    contrast: ContrastConfig) -> DetectionCriterion:
    """Voxel-DETR's criterion, or ConQueR's when ``contrast.enabled``."""
    if contrast.enabled:
        return QueryContrastCriterion(num_classes, loss, coder, contrast)
    return DetectionCriterion(num_classes, loss, coder)
