"""Model outputs -> boxes (DETR's ``PostProcess``): the one place predictions are decoded."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from conquer.classes import CLASS_TYPES
from conquer.models.outputs import HeadOutput
from conquer.ops.box_coder import CODE_SIZE, BoxCoder, best_heading, wrap_angle


class PostProcess:
    """The last decoder layer's top (query, class) pairs by sigmoid score, as metric boxes.

    With ``heading_regression = "axis"`` a box whose direction logit is > 0 is turned by pi,
    or (the "points" direction head) turned to the heading the head reads best.
    """

    def __init__(self, coder: BoxCoder, heading_regression: str):
        self.coder = coder
        self.turn_by_direction = heading_regression == "axis"

    @torch.no_grad()
    def __call__(self, out: HeadOutput, max_detections: int | None = None) -> list[dict[str, Tensor]]:
        """Per frame ``boxes`` [N, 7] (metric, vehicle frame), ``scores`` [N], ``labels`` [N] (WOD
        type codes), N = ``max_detections`` (default: every query x class pair); selection
        (threshold / NMS / top-N) is eval's."""
        probs = out.logits.sigmoid()  # [B, Q, K]
        b, q, k = probs.shape
        n = min(max_detections or q, q * k)
        scores, flat = probs.reshape(b, -1).topk(n, dim=1)
        query, cls = flat // k, flat % k
        codes = torch.gather(out.codes, 1, query[..., None].expand(-1, -1, CODE_SIZE))
        boxes = self.coder.decode(codes)
        if out.heading_scores is not None:  # the "points" head: the candidate heading it scores best
            scores_j = out.heading_scores
            boxes[..., 6] = best_heading(boxes[..., 6], torch.gather(
                scores_j, 1, query[..., None].expand(-1, -1, scores_j.shape[-1])))
        elif self.turn_by_direction:
            turn = torch.gather(out.direction, 1, query) > 0
            boxes[..., 6] = wrap_angle(boxes[..., 6] + turn.to(boxes) * math.pi)
        types = torch.as_tensor(CLASS_TYPES, device=cls.device)[cls]
        return [{"boxes": boxes[i], "scores": scores[i], "labels": types[i]} for i in range(b)]
