"""Query Contrast's InfoNCE against a hand computation, and each loss switch changes the value."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from conquer.config import ContrastConfig
from conquer.losses.contrast import contrast_loss, info_nce


def _hand_infonce(gt, qs, pos, allowed, tau):
    """-log(exp(cos(gt, q_pos)/tau) / sum_k exp(cos(gt, q_k)/tau)) with Python floats."""
    def cos(a, b):
        return sum(x * y for x, y in zip(a, b)) / math.sqrt(sum(x * x for x in a) * sum(y * y for y in b))
    num = math.exp(cos(gt, qs[pos]) / tau)
    den = sum(math.exp(cos(gt, q) / tau) for k, q in enumerate(qs) if allowed[k])
    return -math.log(num / den)


def test_info_nce_matches_a_hand_computation():
    torch.manual_seed(0)
    gt = torch.randn(2, 3, dtype=torch.float64)
    qs = torch.randn(4, 3, dtype=torch.float64)
    pos = torch.tensor([2, 0])
    allowed = torch.tensor([[True, True, True, True], [True, False, True, False]])
    sim = torch.nn.functional.normalize(gt, dim=-1) @ torch.nn.functional.normalize(qs, dim=-1).T
    got = info_nce(sim, pos, allowed, 0.7)
    for i in range(2):
        want = _hand_infonce(gt[i].tolist(), qs.tolist(), int(pos[i]), allowed[i].tolist(), 0.7)
        assert abs(got[i].item() - want) < 1e-12


def _example():
    """One scene, 3 GT slots (2 real), 2 noised copies, 5 queries; GT0 <-> query 3, GT1 <-> query 1."""
    g = torch.Generator().manual_seed(1)
    query = torch.randn(1, 5, 4, generator=g, dtype=torch.float64)
    gts = torch.randn(1, 2, 3, 4, generator=g, dtype=torch.float64)
    valid = torch.tensor([[True, True, False]])
    indices = [(torch.tensor([3, 1]), torch.tensor([0, 1]))]
    return query, gts, valid, indices


def test_contrast_loss_is_the_papers_equation_summed_over_copies():
    query, gts, valid, indices = _example()
    cfg = ContrastConfig(enabled=True, tau=0.7)
    got = contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
    qs = query[0].tolist()
    want = 0.0
    for m, pos in ((0, 3), (1, 1)):  # padding slot 2 never counts
        for t in range(2):
            want += _hand_infonce(gts[0, t, m].tolist(), qs, pos, [True] * 5, 0.7)
    assert abs(got.item() - want / 2.0) < 1e-12


def test_unmatched_negatives_drop_the_other_positive():
    query, gts, valid, indices = _example()
    cfg = ContrastConfig(enabled=True, negatives="unmatched")
    got = contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
    qs = query[0].tolist()
    want = 0.0
    for m, pos, other in ((0, 3, 1), (1, 1, 3)):
        allowed = [k != other for k in range(5)]
        for t in range(2):
            want += _hand_infonce(gts[0, t, m].tolist(), qs, pos, allowed, cfg.tau)
    assert abs(got.item() - want / 2.0) < 1e-12


@pytest.mark.parametrize("change", [
    {"negatives": "unmatched"}, {"group_reduction": "mean"}, {"similarity": "kd_mse"}, {"tau": 0.2},
])
def test_each_switch_changes_the_loss(change):
    query, gts, valid, indices = _example()
    base = ContrastConfig(enabled=True)
    a = contrast_loss(query, gts, valid, indices, base, 2.0)
    b = contrast_loss(query, gts, valid, indices, dataclasses.replace(base, **change), 2.0)
    assert abs(a.item() - b.item()) > 1e-6


def test_kd_mse_is_the_squared_distance_to_the_positive_only():
    query, gts, valid, indices = _example()
    cfg = ContrastConfig(enabled=True, similarity="kd_mse")
    got = contrast_loss(query, gts, valid, indices, cfg, 2.0)
    want = sum(((query[0, q] - gts[0, t, m]) ** 2).mean() for m, q in ((0, 3), (1, 1)) for t in range(2)) / 2.0
    assert abs(got.item() - want.item()) < 1e-12
    # No negatives: moving an unmatched query changes nothing.
    query2 = query.clone()
    query2[0, 0] += 5.0
    assert contrast_loss(query2, gts, valid, indices, cfg, 2.0).item() == got.item()


def test_giou_similarity_uses_the_boxes():
    query, gts, valid, indices = _example()
    cfg = ContrastConfig(enabled=True, similarity="giou")
    q_boxes = torch.tensor([[[i * 3.0, 0, 0, 2, 1, 1, 0] for i in range(5)]], dtype=torch.float64, requires_grad=True)
    g_boxes = torch.zeros(1, 2, 3, 7, dtype=torch.float64)
    g_boxes[..., 3:6] = 1.0
    g_boxes[0, :, 0, 0] = 9.0  # GT0's copies sit on query 3
    g_boxes[0, :, 1, 0] = 3.0  # GT1's on query 1
    loss = contrast_loss(query, gts, valid, indices, cfg, 2.0, g_boxes, q_boxes)
    moved = q_boxes.detach().clone()
    moved[0, 3, 0] = 20.0  # the positive of GT0 moves away: a worse contrast
    assert contrast_loss(query, gts, valid, indices, cfg, 2.0, g_boxes, moved).item() > loss.item()
    loss.backward()
    assert q_boxes.grad.abs().sum() > 0
