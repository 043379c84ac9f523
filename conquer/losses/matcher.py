"""Hungarian matching between queries and ground truth (DETR), with the detection costs.

Cost = c_class * focal class cost + c_bbox * L1 on box codes + c_giou * (-GIoU)
[+ c_heading * L1 on the heading when the GIoU is axis-aligned, as the released code], the
weights ``model.matcher``'s, the vectors compared the losses' (``model.loss``).
Solved per sample with ``scipy.optimize.linear_sum_assignment``.

Many queries, few GTs (the proposal head's thousands of BEV cells): the GIoU, the costly
term, is computed only for the queries that can take part in an optimal assignment. A GT
is matched to one of its M cheapest queries (M = the GT count: with a cheaper query free,
swapping to it would lower the total), and a query's cost is at least the other terms
minus ``c_giou`` (GIoU <= 1), or the other terms alone where its box cannot overlap the
GT's in BEV (GIoU <= 0 there). So the queries whose lower bound reaches below a GT's M-th
cheapest exact cost among the likely ones are the only ones that matter; the assignment
is solved among them and is the full problem's (``tests/losses/test_matcher.py``).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from conquer.config import LossConfig, MatcherConfig
from conquer.ops.box_coder import MIN_SIZE, BoxCoder, sigmoid_heading_code
from conquer.ops.giou import pairwise_giou_3d


def focal_class_cost(logits: torch.Tensor, labels: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """[Q, K] logits, [M] labels -> [Q, M] focal matching cost (Deformable DETR's)."""
    prob = logits.sigmoid()
    neg = (1 - alpha) * prob.pow(gamma) * -(1 - prob + 1e-8).log()
    pos = alpha * (1 - prob).pow(gamma) * -(prob + 1e-8).log()
    return pos[:, labels] - neg[:, labels]


def box_cost_dims(giou_mode: str) -> slice:
    """Code dims the box L1 covers: centre + size, plus (sin, cos) unless a heading term does."""
    return slice(0, 6) if giou_mode == "axis_aligned" else slice(0, 8)


def regression_vector(codes: torch.Tensor, cfg: LossConfig, coder: BoxCoder | None = None) -> torch.Tensor:
    """The values the box L1 / smooth L1 compares: the codes' centre, size and (sin, cos)
    (heading dims only without the separate heading term), sizes as codes or as logs,
    centres as codes or in metres.

    ``heading_regression = "axis"`` compares (sin 2h, cos 2h) instead of (sin h, cos h);
    ``"code"`` the released code's single heading code (h + pi) / 2 pi.
    ``size_regression = "log"`` compares ``log`` sizes: a size code is a fraction of the
    range extent (an 0.7 m pedestrian is 0.009 of an 80 m range), so an L1 on codes barely
    sees size errors of small objects, and boxes drift large; in log space a 10 % size
    error costs the same for every object. ``centre_regression = "metric"`` compares
    centres in metres for the same reason (a 1 m miss is 0.0125 of an 80 m range: inside
    the smooth L1's quadratic zone, where its gradient all but vanishes).
    """
    v = codes[..., box_cost_dims(cfg.giou_mode)]
    if v.shape[-1] == 8:
        v = torch.cat([v[..., :6], heading_vector(v[..., 6:8], cfg)], dim=-1)
    if cfg.centre_regression == "metric":
        if coder is None:
            raise ValueError("centre_regression = 'metric' needs the box coder (the range extent)")
        v = torch.cat([v[..., :3] * coder.extent.to(v), v[..., 3:]], dim=-1)
    if cfg.size_regression == "log":
        v = torch.cat([v[..., :3], v[..., 3:6].clamp(min=MIN_SIZE).log(), v[..., 6:]], dim=-1)
    return v


def axis_vector(sincos: torch.Tensor) -> torch.Tensor:
    """(sin h, cos h) [..., 2] -> (sin 2h, cos 2h): the box axis, the same for h and h + pi."""
    s, c = sincos[..., 0], sincos[..., 1]
    norm = (s * s + c * c).clamp(min=1e-12)
    return torch.stack([2 * s * c / norm, (c * c - s * s) / norm], dim=-1)


def heading_code(sincos: torch.Tensor) -> torch.Tensor:
    """(sin h, cos h) [..., 2] -> [..., 1] the released code's heading code
    (:func:`~conquer.ops.box_coder.sigmoid_heading_code`)."""
    return sigmoid_heading_code(sincos[..., 0], sincos[..., 1])[..., None]


def heading_vector(sincos: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """What heading regressions and costs compare: the code's heading code, the axis, or the
    (sin, cos) itself."""
    if cfg.heading_regression == "code":
        return heading_code(sincos)
    return axis_vector(sincos) if cfg.heading_regression == "axis" else sincos


def direction_target(pred_sincos: torch.Tensor, gt_sincos: torch.Tensor) -> torch.Tensor:
    """1 where the predicted heading points away from the GT's (cos of the difference < 0):
    the box must be turned by pi."""
    cos_diff = pred_sincos[..., 1] * gt_sincos[..., 1] + pred_sincos[..., 0] * gt_sincos[..., 0]
    return (cos_diff < 0).to(pred_sincos.dtype)


class HungarianMatcher:
    """Match each sample's queries to its GTs minimising the total cost."""

    def __init__(self, costs: MatcherConfig, compared: LossConfig, coder: BoxCoder):
        self.costs = costs
        self.compared = compared  # what the costs compare: the losses' vectors and focal parameters
        self.coder = coder

    #: Fewer queries than this many per GT: the full cost matrix (pruning would not pay).
    PRUNE_FROM_QUERIES_PER_GT = 8
    #: Queries per GT whose exact costs set the pruning bound (a few more than the GT count).
    PRUNE_SPARE = 8

    def _partial_cost(self, logits: torch.Tensor, codes: torch.Tensor, target: dict) -> torch.Tensor:
        """[Q, M] every cost term but the GIoU's."""
        c, v = self.costs, self.compared
        labels, t_codes = target["labels"], target["codes"]
        cost = c.cls_cost * focal_class_cost(logits, labels, v.focal_alpha, v.focal_gamma)
        cost = cost + c.bbox_cost * torch.cdist(regression_vector(codes, v, self.coder),
                                                regression_vector(t_codes.to(codes), v, self.coder), p=1)
        if c.heading_cost:
            cost = cost + c.heading_cost * torch.cdist(heading_vector(codes[:, 6:8], v),
                                                       heading_vector(t_codes[:, 6:8].to(codes), v), p=1)
        return cost

    def _giou_cost(self, boxes: torch.Tensor, target: dict) -> torch.Tensor:
        """[Q, M] -c_giou * GIoU of metric ``boxes`` [Q, 7] (float64) with the target's."""
        giou = pairwise_giou_3d(boxes, target["boxes"].double(), self.compared.giou_mode)
        return -self.costs.giou_cost * giou

    @torch.no_grad()
    def cost_matrix(self, logits: torch.Tensor, codes: torch.Tensor, target: dict) -> torch.Tensor:
        """[Q, K] logits, [Q, 8] codes, target dict -> [Q, M] cost."""
        cost = self._partial_cost(logits, codes, target)
        return cost + self._giou_cost(self.coder.decode(codes.double()), target).to(cost)

    @torch.no_grad()
    def _assign(self, logits: torch.Tensor, codes: torch.Tensor, target: dict) -> tuple[np.ndarray, np.ndarray]:
        """The optimal (rows, cols) of one sample, the GIoU computed only where it can matter."""
        q, m = codes.shape[0], len(target["labels"])
        if q < self.PRUNE_FROM_QUERIES_PER_GT * m + 64:
            return linear_sum_assignment(self.cost_matrix(logits, codes, target).cpu().numpy())
        partial = self._partial_cost(logits, codes, target).double()  # [Q, M]
        boxes = self.coder.decode(codes.double())
        t_boxes = target["boxes"].double().to(boxes.device)
        # BEV circumradii: boxes farther apart than their sum cannot overlap, so GIoU <= 0.
        reach = torch.hypot(boxes[:, 3], boxes[:, 4])[:, None] / 2 + torch.hypot(t_boxes[:, 3], t_boxes[:, 4]) / 2
        apart = torch.cdist(boxes[:, :2], t_boxes[:, :2]) > reach
        lower = partial - self.costs.giou_cost * (~apart).to(partial)  # [Q, M]
        known = torch.zeros(q, dtype=torch.bool, device=codes.device)
        known[lower.topk(min(q, m + self.PRUNE_SPARE), dim=0, largest=False).indices.flatten()] = True
        cost = torch.full_like(partial, float("inf"))
        while True:  # the likely queries, then any whose bound still reaches a GT's M cheapest
            rows = (known & torch.isinf(cost[:, 0])).nonzero()[:, 0]
            if len(rows) == 0:
                break
            cost[rows] = partial[rows] + self._giou_cost(boxes[rows], target)
            kth = cost.kthvalue(m, dim=0).values  # [M] each GT's M-th cheapest known cost
            known |= (lower <= kth[None]).any(dim=1)
        rows = known.nonzero()[:, 0]
        sub_rows, cols = linear_sum_assignment(cost[rows].cpu().numpy())
        return rows.cpu().numpy()[sub_rows], cols

    @torch.no_grad()
    def __call__(self, logits: torch.Tensor, codes: torch.Tensor,
                 targets: list[dict]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per sample ``(query indices, target indices)``, both int64 [min(Q, M)].

        Args:
            logits: [B, Q, K] class logits.
            codes: [B, Q, 8] box codes.
            targets: B dicts with ``labels`` [M] (class index), ``codes`` [M, 8], ``boxes`` [M, 7].
        """
        out = []
        for b, target in enumerate(targets):
            if len(target["labels"]) == 0:
                empty = torch.zeros(0, dtype=torch.int64)
                out.append((empty, empty))
                continue
            rows, cols = self._assign(logits[b], codes[b], target)
            out.append((torch.as_tensor(rows, dtype=torch.int64), torch.as_tensor(cols, dtype=torch.int64)))
        return out

    @torch.no_grad()
    def one_to_many(self, logits: torch.Tensor, codes: torch.Tensor, targets: list[dict],
                    k: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per sample the ``k`` lowest-cost queries of every GT (a query claimed by several
        GTs goes to the cheapest), as ``(query indices, target indices)``."""
        out = []
        for b, target in enumerate(targets):
            m = len(target["labels"])
            if m == 0:
                empty = torch.zeros(0, dtype=torch.int64)
                out.append((empty, empty))
                continue
            cost = self.cost_matrix(logits[b], codes[b], target).cpu()
            vals, rows = cost.topk(min(k, cost.shape[0]), dim=0, largest=False)  # [k, M]
            cols = torch.arange(m).expand_as(rows)
            order = torch.argsort(vals.flatten(), stable=True)
            rows, cols = rows.flatten()[order].numpy(), cols.flatten()[order].numpy()
            _, first = np.unique(rows, return_index=True)  # each query's cheapest GT
            out.append((torch.as_tensor(rows[first], dtype=torch.int64),
                        torch.as_tensor(cols[first], dtype=torch.int64)))
        return out
