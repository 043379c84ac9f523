"""Which encoder proposals become the decoder's queries (``model.transformer.proposal_selection``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from conquer.ops.nms import rotated_nms


def select_queries(logits: Tensor, shape: tuple[int, int], k: int, mode: str = "topk",
                   boxes: Tensor | None = None, nms_iou: float = 0.3, candidates: int = 4) -> Tensor:
    """Indices [B, k] of the BEV cells whose proposals become queries.

    ``logits`` [B, H*W] are the class-agnostic proposal scores over the ``shape`` = (H, W)
    map. ``"topk"``: the k best. ``"local_max"``: cells that are the maximum of their 3 x 3
    neighbourhood first, then the others, each group by score. ``"nms"``: among the best
    ``candidates * k`` cells, the survivors of rotated BEV NMS at ``nms_iou`` on their
    proposal ``boxes`` [B, H*W, 7] (metric) first, then the suppressed, each by score.
    """
    k = min(k, logits.shape[1])
    if mode == "topk":
        return logits.detach().topk(k, dim=1).indices
    # At least float32: under AMP, fp16 scores plus the bonus below would tie close scores.
    key = logits.detach().to(torch.promote_types(logits.dtype, torch.float32))
    bonus = key.max() - key.min() + 1.0  # lifts a cell above every cell without it
    if mode == "local_max":
        grid = key.reshape(-1, 1, *shape)
        peak = (grid == F.max_pool2d(grid, 3, stride=1, padding=1)).flatten(1)
        return (key + peak.to(key) * bonus).topk(k, dim=1).indices
    if mode != "nms":
        raise ValueError(f"unknown proposal selection {mode!r}")
    if boxes is None:
        raise ValueError("proposal_selection = 'nms' needs the proposal boxes")
    b = key.shape[0]
    cand_key, cand = key.topk(min(candidates * k, key.shape[1]), dim=1)  # [B, C]
    cand_boxes = torch.gather(boxes.detach(), 1, cand[..., None].expand(-1, -1, boxes.shape[-1]))
    frame = torch.arange(b, device=key.device)[:, None].expand_as(cand)
    keep = rotated_nms(cand_boxes.reshape(-1, boxes.shape[-1]), cand_key.flatten(), frame.flatten(), nms_iou,
                       "bev").reshape(b, -1)
    return torch.gather(cand, 1, (cand_key + keep.to(key) * bonus).topk(k, dim=1).indices)
