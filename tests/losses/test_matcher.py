from __future__ import annotations

import itertools
import math

import pytest
import torch

from conquer.config import LossConfig, MatcherConfig, ModelConfig
from conquer.losses.criterion import SetCriterion
from conquer.losses.matcher import (
    HungarianMatcher,
    axis_vector,
    direction_target,
    heading_code,
    regression_vector,
)
from conquer.models.outputs import ModelOutput
from conquer.ops.box_coder import BoxCoder
from tests.support.outputs import head

CODER = BoxCoder((-40, -40, -2, 40, 40, 4))


def _targets(m, seed):
    g = torch.Generator().manual_seed(seed)
    boxes = torch.cat([torch.rand(m, 2, generator=g) * 60 - 30, torch.rand(m, 1, generator=g),
                       1 + 3 * torch.rand(m, 3, generator=g), torch.rand(m, 1, generator=g) * 6 - 3], 1).double()
    return {"labels": torch.randint(0, 3, (m,), generator=g), "boxes": boxes, "codes": CODER.encode(boxes)}


def test_matcher_equals_brute_force():
    for seed in range(5):
        q, m = 5, 3
        g = torch.Generator().manual_seed(100 + seed)
        logits = torch.randn(1, q, 3, generator=g).double()
        t = _targets(m, seed)
        codes = (t["codes"][torch.randint(0, m, (q,), generator=g)]
                 + 0.02 * torch.randn(q, 8, generator=g).double())[None]
        codes[..., :6] = codes[..., :6].clamp(0.01, 0.99)
        matcher = HungarianMatcher(MatcherConfig(), LossConfig(), CODER)
        (rows, cols), = matcher(logits, codes, [t])
        cost = matcher.cost_matrix(logits[0], codes[0], t)
        best = min(
            (sum(cost[p[j], j].item() for j in range(m)), p) for p in itertools.permutations(range(q), m)
        )
        got = sum(cost[r, c].item() for r, c in zip(rows.tolist(), cols.tolist()))
        assert abs(got - best[0]) < 1e-9


@pytest.mark.parametrize("loss", [LossConfig(), LossConfig(centre_regression="metric", size_regression="log",
                                                 bbox_weight=1.0, heading_regression="axis")])
def test_many_queries_match_as_the_full_cost_matrix(loss, monkeypatch):
    """The proposal head's case (a 64 x 64 map of cells, 30 GTs): the pruned GIoU gives the
    full problem's assignment, and it computes the GIoU for a small part of the cells only."""
    g = torch.Generator().manual_seed(5)
    t = _targets(30, 7)
    ys, xs = torch.meshgrid((torch.arange(64) + 0.5) / 64, (torch.arange(64) + 0.5) / 64, indexing="ij")
    codes = torch.zeros(1, 64 * 64, 8, dtype=torch.float64)
    codes[0, :, 0], codes[0, :, 1] = xs.flatten(), ys.flatten()
    codes[0, :, 2:6] = 0.3 + 0.05 * torch.rand(64 * 64, 4, generator=g, dtype=torch.float64)
    angle = torch.rand(64 * 64, generator=g, dtype=torch.float64) * 6.3
    codes[0, :, 6], codes[0, :, 7] = angle.sin(), angle.cos()
    logits = torch.randn(1, 64 * 64, 3, generator=g, dtype=torch.float64)
    matcher = HungarianMatcher(MatcherConfig(bbox_cost=loss.bbox_weight), loss, CODER)
    full = matcher.cost_matrix(logits[0], codes[0], t)
    rows_giou = []
    real = matcher._giou_cost
    monkeypatch.setattr(matcher, "_giou_cost",
                        lambda boxes, target: rows_giou.append(len(boxes)) or real(boxes, target))
    (rows, cols), = matcher(logits, codes, [t])
    import scipy.optimize

    want_r, want_c = scipy.optimize.linear_sum_assignment(full.numpy())
    assert sorted(zip(rows.tolist(), cols.tolist())) == sorted(zip(want_r.tolist(), want_c.tolist()))
    if loss.centre_regression == "metric":  # code-space centres cost little for a far box: no pruning there
        assert 0 < sum(rows_giou) < 64 * 64 / 2  # measured: 1406 of 4096


def test_criterion_empty_targets_and_gradients():
    crit = SetCriterion(ModelConfig(), CODER)
    logits = torch.randn(2, 6, 3, requires_grad=True)
    raw = torch.randn(2, 6, 8, requires_grad=True)
    codes = torch.cat([raw[..., :6].sigmoid(), raw[..., 6:]], -1)
    targets = [_targets(2, 0), {"labels": torch.zeros(0, dtype=torch.long), "boxes": torch.zeros(0, 7).double(),
                                "codes": torch.zeros(0, 8).double()}]
    out = ModelOutput(heads=[head(logits, codes)], enc=head(logits[..., :1], codes),
                      query_index=torch.arange(6).expand(2, 6))  # every cell a query
    result = crit(out, targets, num_boxes=2)
    total, parts, idx = result.total, result.terms, result.indices
    total.backward()
    assert torch.isfinite(total) and logits.grad.abs().sum() > 0 and raw.grad.abs().sum() > 0
    assert len(idx["dec0"][0][0]) == 2 and len(idx["dec0"][1][0]) == 0
    assert set(parts) == {f"{h}/{p}" for h in ("enc", "dec0") for p in ("cls", "bbox", "giou")}
    # All-empty batch still gives a finite loss (focal on negatives only).
    empty = [targets[1], targets[1]]
    total = crit(ModelOutput(heads=[head(logits, codes)]), empty, num_boxes=0).total
    assert torch.isfinite(total)


def test_log_size_regression_weighs_relative_size_errors():
    """With ``size_regression = "log"`` a 2x size error costs the same for a pedestrian and a
    vehicle; with range-normalised codes the pedestrian's error is 6x cheaper."""
    from conquer.losses.matcher import regression_vector
    from conquer.ops.box_coder import BoxCoder

    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    gt = torch.tensor([[0.0, 0.0, 0.9, 0.7, 0.7, 1.8, 0.3], [10.0, 0.0, 0.9, 4.5, 2.0, 1.7, 0.3]], dtype=torch.float64)
    pred = gt.clone()
    pred[:, 3:5] *= 2.0
    costs = {}
    for mode in ("code", "log"):
        cfg = LossConfig(size_regression=mode)
        diff = (regression_vector(coder.encode(pred), cfg) - regression_vector(coder.encode(gt), cfg)).abs().sum(-1)
        costs[mode] = diff
    assert torch.allclose(costs["log"][0], costs["log"][1])
    assert costs["code"][0] < costs["code"][1] / 4


def test_one_to_many_gives_each_gt_its_cheapest_free_queries(monkeypatch):
    torch.manual_seed(0)
    cost = torch.rand(30, 4, dtype=torch.float64)
    matcher = HungarianMatcher(MatcherConfig(), LossConfig(), CODER)
    monkeypatch.setattr(matcher, "cost_matrix", lambda logits, codes, target: cost)
    target = {"labels": torch.zeros(4, dtype=torch.long)}
    (rows, cols), = matcher.one_to_many(torch.zeros(1, 30, 1), torch.zeros(1, 30, 8), [target], k=5)
    assert len(set(rows.tolist())) == len(rows)  # a query has one GT at most
    top = cost.topk(5, dim=0, largest=False).indices  # [5, M]
    for q, g in zip(rows.tolist(), cols.tolist()):
        assert q in top[:, g].tolist()  # among its GT's 5 cheapest
        claim = [m for m in range(4) if q in top[:, m].tolist()]
        assert g == min(claim, key=lambda m: cost[q, m].item())  # and the cheapest of the GTs that want it
    # every (query, GT) pair of the top-5 lists is either assigned or lost to a cheaper GT
    assert len(rows) == len({q for m in range(4) for q in top[:, m].tolist()})


def test_axis_heading_is_blind_to_a_pi_turn():
    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    box = torch.tensor([[3.0, -5.0, 0.8, 4.5, 1.9, 1.6, 0.4]], dtype=torch.float64)
    turned, quarter = box.clone(), box.clone()
    turned[:, 6] += math.pi
    quarter[:, 6] += math.pi / 2
    codes = [coder.encode(b) for b in (box, turned, quarter)]
    axis, sincos = LossConfig(heading_regression="axis"), LossConfig(heading_regression="sincos")
    v = [regression_vector(c, axis, coder) for c in codes]
    torch.testing.assert_close(v[0], v[1])
    assert (v[0] - v[2]).abs().max() > 1.0  # a quarter turn is a different axis
    assert (regression_vector(codes[0], sincos, coder) - regression_vector(codes[1], sincos, coder)).abs().max() > 1.0
    torch.testing.assert_close(axis_vector(codes[0][:, 6:8]), torch.tensor([[math.sin(0.8), math.cos(0.8)]],
                                                                            dtype=torch.float64))


def test_axis_heading_term_and_cost_are_blind_to_a_pi_turn():
    # With the axis-aligned GIoU the heading is a separate L1 term and matching cost: in
    # "axis" mode both compare axes too.
    boxes = torch.tensor([[3.0, -5.0, 0.8, 4.5, 1.9, 1.6, 0.4]], dtype=torch.float64)
    turned = boxes.clone()
    turned[:, 6] += math.pi
    target = {"labels": torch.tensor([0]), "boxes": turned, "codes": CODER.encode(turned)}
    pred = CODER.encode(boxes)
    logits = torch.zeros(1, 3, dtype=torch.float64)
    for mode, blind in (("axis", True), ("sincos", False)):
        cfg = LossConfig(giou_mode="axis_aligned", heading_weight=4.0, heading_regression=mode)
        same = {"labels": torch.tensor([0]), "boxes": boxes, "codes": pred}
        costs = MatcherConfig(heading_cost=4.0)
        cost = HungarianMatcher(costs, cfg, CODER).cost_matrix(logits, pred, target)
        ref = HungarianMatcher(costs, cfg, CODER).cost_matrix(logits, pred, same)
        assert torch.allclose(cost, ref) == blind
        crit = SetCriterion(ModelConfig(loss=cfg), CODER)
        idx = [(torch.tensor([0]), torch.tensor([0]))]
        losses = crit.head_terms("dec0", logits[None], pred[None], [target], 1.0, idx)
        assert (losses["dec0/heading"].item() < 1e-9) == blind


def test_code_heading_is_the_released_codes_sigmoid_code():
    """The code's heading: one number (h + pi) / 2 pi under the box L1 and its cost; with the
    axis-aligned GIoU its separate "rad" L1 (weight 4) compares the same number."""
    h = torch.tensor([0.4, -2.0, math.pi - 0.01, -math.pi + 0.01], dtype=torch.float64)
    boxes = torch.zeros(4, 7, dtype=torch.float64)
    boxes[:, 3:6] = torch.tensor([4.5, 1.9, 1.6], dtype=torch.float64)
    boxes[:, 6] = h
    codes = CODER.encode(boxes)
    cfg = LossConfig(heading_regression="code")
    v = regression_vector(codes, cfg, CODER)
    assert v.shape == (4, 7)  # 6 box codes + 1 heading code (the code's 7-number box)
    torch.testing.assert_close(v[:, 6], (h + math.pi) / (2 * math.pi))
    torch.testing.assert_close(heading_code(codes[:, 6:8])[:, 0], (h + math.pi) / (2 * math.pi))
    # The code's code jumps where the heading wraps: 0.02 rad apart, ~1 apart in code.
    assert (v[2, 6] - v[3, 6]).abs() > 0.99
    # The full released-code combination: box L1 on the 6 codes, heading L1 weight 4 on the code.
    full = LossConfig(giou_mode="axis_aligned", heading_weight=4.0, heading_regression="code")
    target = {"labels": torch.tensor([0]), "boxes": boxes[1:2], "codes": codes[1:2]}
    crit = SetCriterion(ModelConfig(loss=full), CODER)
    losses = crit.head_terms("dec0", torch.zeros(1, 1, 3, dtype=torch.float64), codes[None, :1], [target], 1.0,
                             [(torch.tensor([0]), torch.tensor([0]))])
    assert losses["dec0/heading"].item() == pytest.approx(abs(0.4 + 2.0) / (2 * math.pi))
    assert regression_vector(codes, full, CODER).shape == (4, 6)


def test_direction_target():
    h = torch.tensor([0.3, 0.3, 3.0, -3.0], dtype=torch.float64)
    gt = torch.tensor([0.5, 0.3 + math.pi - 0.4, -3.1, 3.1], dtype=torch.float64)
    sc = lambda a: torch.stack([a.sin(), a.cos()], -1)  # noqa: E731
    assert direction_target(sc(h), sc(gt)).tolist() == [0.0, 1.0, 0.0, 0.0]


def test_matching_follows_the_matcher_costs_not_the_loss_weights():
    """A loss weight moves the loss, not the matching; the matcher's own cost does."""
    g = torch.Generator().manual_seed(3)
    t = _targets(3, 2)
    logits = torch.randn(1, 12, 3, generator=g, dtype=torch.float64)
    codes = (t["codes"][torch.randint(0, 3, (12,), generator=g)] + 0.05 * torch.randn(12, 8, generator=g,
                                                                                      dtype=torch.float64))[None]
    codes[..., :6] = codes[..., :6].clamp(0.01, 0.99)
    base = HungarianMatcher(MatcherConfig(), LossConfig(), CODER).cost_matrix(logits[0], codes[0], t)
    heavy_loss = LossConfig(bbox_weight=40.0, cls_weight=0.0)
    assert torch.equal(HungarianMatcher(MatcherConfig(), heavy_loss, CODER).cost_matrix(logits[0], codes[0], t), base)
    moved = HungarianMatcher(MatcherConfig(bbox_cost=40.0), LossConfig(), CODER).cost_matrix(logits[0], codes[0], t)
    assert not torch.allclose(moved, base)
    # Through the criterion: the same matching for either loss weight, a different total.
    out = ModelOutput(heads=[head(logits, codes)])
    a = SetCriterion(ModelConfig(), CODER)(out, [t], 3.0)
    b = SetCriterion(ModelConfig(loss=heavy_loss), CODER)(out, [t], 3.0)
    assert all(torch.equal(x, y) for (x, _), (y, _) in zip(a.indices["dec0"], b.indices["dec0"]))
    assert a.total.item() != b.total.item()
