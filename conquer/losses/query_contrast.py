"""The Query Contrast loss (ConQueR), for GT ``i`` of a scene matched to query ``j`` (the paper's equation)::

    L_QC(i) = - sum_t log( exp(s(b_i^t, g(q_j)) / tau) / sum_k exp(s(b_i^t, g(q_k)) / tau) )

``b_i^t`` the EMA decoder's embedding of the ``t``-th noised copy of GT ``i``, ``q_k``
the online decoder's query embeddings, ``s`` the cosine similarity; at every decoder
layer, normalised by the number of GTs, weighted by ``model.query_contrast.weight``. Switches
(see :class:`~conquer.config.QueryContrastConfig`): positives from each layer's own Hungarian
match or the last layer's; negatives all other queries or only the unmatched ones; sum or
mean over ``t``; similarity cosine, GIoU of the boxes, or ``kd_mse`` (MSE to the
positive's embedding, no negatives).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from conquer.config import QueryContrastConfig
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


def query_contrast_loss(query_embed: torch.Tensor, gt_embed: torch.Tensor, valid: torch.Tensor,
                  indices: list[tuple[torch.Tensor, torch.Tensor]], cfg: QueryContrastConfig, num_boxes: float,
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
