"""A head's matched (query, GT) pairs, gathered: what its box terms and direction statistics compare."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Matched:
    """A head's matched (query, GT) pairs, gathered: what the box terms compare."""

    b_idx: torch.Tensor  # [N] sample of each pair
    q_idx: torch.Tensor  # [N] query (row) of each pair
    labels: torch.Tensor  # [N] the GT's class index
    src: torch.Tensor  # [N, 8] the predicted codes
    tgt: torch.Tensor  # [N, 8] the GT's codes
    tgt_boxes: torch.Tensor  # [N, 7] the GT's metric boxes

    @staticmethod
    def gather(codes: torch.Tensor, targets: list[dict], indices: list) -> Matched:
        """The pairs of ``indices`` (per sample ``(query indices, GT indices)``) from ``codes`` [B, Q, 8]."""
        b_idx = torch.cat([torch.full_like(q, b) for b, (q, _) in enumerate(indices)])
        q_idx = torch.cat([q for q, _ in indices])
        labels = torch.cat([t["labels"][g] for t, (_, g) in zip(targets, indices)]).to(codes.device)
        src = codes[b_idx, q_idx]
        tgt = torch.cat([t["codes"][g] for t, (_, g) in zip(targets, indices)]).to(src)
        tgt_boxes = torch.cat([t["boxes"][g] for t, (_, g) in zip(targets, indices)]).to(src)
        return Matched(b_idx, q_idx, labels, src, tgt, tgt_boxes)
