"""Query Contrast's InfoNCE against a hand computation, each loss switch changes the value."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from conquer.config import QueryContrastConfig
from conquer.losses.query_contrast import info_nce, query_contrast_loss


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
    cfg = QueryContrastConfig(enabled=True, tau=0.7, group_reduction="sum")
    got = query_contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
    qs = query[0].tolist()
    want = 0.0
    for m, pos in ((0, 3), (1, 1)):  # padding slot 2 never counts
        for t in range(2):
            want += _hand_infonce(gts[0, t, m].tolist(), qs, pos, [True] * 5, 0.7)
    assert abs(got.item() - want / 2.0) < 1e-12


@pytest.mark.parametrize("name", ["conquer_wod", "conquer_wide_wod"])
def test_paper_configs_weigh_the_contrast_as_the_released_code(name):
    """The paper configs' Query Contrast equals the released code's scale on the same per-copy
    terms: 0.2 x the mean over the T copies, summed over GTs, over the GT count
    (EFG voxel_detr.py:239-243), not 0.2 x their sum (T times that)."""
    from pathlib import Path

    from conquer.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / f"{name}.toml").model.query_contrast
    query, gts, valid, indices = _example()
    qs = query[0].tolist()
    per_copy = {(m, t): _hand_infonce(gts[0, t, m].tolist(), qs, pos, [True] * 5, cfg.tau)
                for m, pos in ((0, 3), (1, 1)) for t in range(2)}  # the config's negatives: all queries
    assert cfg.negatives == "all"
    code = 0.2 * sum(sum(per_copy[m, t] for t in range(2)) / 2 for m in (0, 1)) / 2.0
    got = cfg.weight * query_contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
    assert abs(got.item() - code) < 1e-12


def test_unmatched_negatives_drop_the_other_positive():
    query, gts, valid, indices = _example()
    cfg = QueryContrastConfig(enabled=True, negatives="unmatched", group_reduction="sum")
    got = query_contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
    qs = query[0].tolist()
    want = 0.0
    for m, pos, other in ((0, 3, 1), (1, 1, 3)):
        allowed = [k != other for k in range(5)]
        for t in range(2):
            want += _hand_infonce(gts[0, t, m].tolist(), qs, pos, allowed, cfg.tau)
    assert abs(got.item() - want / 2.0) < 1e-12


@pytest.mark.parametrize("change", [
    {"negatives": "unmatched"}, {"group_reduction": "sum"}, {"similarity": "kd_mse"}, {"tau": 0.2},
])
def test_each_switch_changes_the_loss(change):
    query, gts, valid, indices = _example()
    base = QueryContrastConfig(enabled=True)
    a = query_contrast_loss(query, gts, valid, indices, base, 2.0)
    b = query_contrast_loss(query, gts, valid, indices, dataclasses.replace(base, **change), 2.0)
    assert abs(a.item() - b.item()) > 1e-6


def test_kd_mse_is_the_squared_distance_to_the_positive_only():
    query, gts, valid, indices = _example()
    cfg = QueryContrastConfig(enabled=True, similarity="kd_mse", group_reduction="sum")
    got = query_contrast_loss(query, gts, valid, indices, cfg, 2.0)
    want = sum(((query[0, q] - gts[0, t, m]) ** 2).mean() for m, q in ((0, 3), (1, 1)) for t in range(2)) / 2.0
    assert abs(got.item() - want.item()) < 1e-12
    # No negatives: moving an unmatched query changes nothing.
    query2 = query.clone()
    query2[0, 0] += 5.0
    assert query_contrast_loss(query2, gts, valid, indices, cfg, 2.0).item() == got.item()


def test_giou_similarity_uses_the_boxes():
    query, gts, valid, indices = _example()
    cfg = QueryContrastConfig(enabled=True, similarity="giou")
    q_boxes = torch.tensor([[[i * 3.0, 0, 0, 2, 1, 1, 0] for i in range(5)]], dtype=torch.float64, requires_grad=True)
    g_boxes = torch.zeros(1, 2, 3, 7, dtype=torch.float64)
    g_boxes[..., 3:6] = 1.0
    g_boxes[0, :, 0, 0] = 9.0  # GT0's copies sit on query 3
    g_boxes[0, :, 1, 0] = 3.0  # GT1's on query 1
    loss = query_contrast_loss(query, gts, valid, indices, cfg, 2.0, g_boxes, q_boxes)
    moved = q_boxes.detach().clone()
    moved[0, 3, 0] = 20.0  # the positive of GT0 moves away: a worse contrast
    assert query_contrast_loss(query, gts, valid, indices, cfg, 2.0, g_boxes, moved).item() > loss.item()
    loss.backward()
    assert q_boxes.grad.abs().sum() > 0
