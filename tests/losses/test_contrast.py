"""Query Contrast's InfoNCE against a hand computation, each loss switch changes the value, and
the denoising loss: negatives trained to background, its terms' weights."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from conquer.config import ContrastConfig, LossConfig
from conquer.losses.contrast import QueryContrastCriterion, contrast_loss, info_nce
from conquer.losses.detection import sigmoid_focal_loss
from conquer.models.query_contrast import make_groups
from conquer.ops.box_coder import BoxCoder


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
    cfg = ContrastConfig(enabled=True, tau=0.7, group_reduction="sum")
    got = contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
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

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / f"{name}.toml").model.contrast
    query, gts, valid, indices = _example()
    qs = query[0].tolist()
    per_copy = {(m, t): _hand_infonce(gts[0, t, m].tolist(), qs, pos, [True] * 5, cfg.tau)
                for m, pos in ((0, 3), (1, 1)) for t in range(2)}  # the config's negatives: all queries
    assert cfg.negatives == "all"
    code = 0.2 * sum(sum(per_copy[m, t] for t in range(2)) / 2 for m in (0, 1)) / 2.0
    got = cfg.weight * contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
    assert abs(got.item() - code) < 1e-12


def test_unmatched_negatives_drop_the_other_positive():
    query, gts, valid, indices = _example()
    cfg = ContrastConfig(enabled=True, negatives="unmatched", group_reduction="sum")
    got = contrast_loss(query, gts, valid, indices, cfg, num_boxes=2.0)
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
    base = ContrastConfig(enabled=True)
    a = contrast_loss(query, gts, valid, indices, base, 2.0)
    b = contrast_loss(query, gts, valid, indices, dataclasses.replace(base, **change), 2.0)
    assert abs(a.item() - b.item()) > 1e-6


def test_kd_mse_is_the_squared_distance_to_the_positive_only():
    query, gts, valid, indices = _example()
    cfg = ContrastConfig(enabled=True, similarity="kd_mse", group_reduction="sum")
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


def _dn_setup(**contrast):
    """Synthetic criterion inputs: 2 scenes (3 GTs, 1 GT), T = 3 denoising groups (+ their
    negatives by default), 2 decoder layers, 5 queries; the contrast itself off."""
    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    g = torch.Generator().manual_seed(0)
    boxes = torch.tensor([[1.0, 2.0, 0.5, 4, 2, 1.5, 0.3], [-8.0, 5.0, 0.8, 0.8, 0.7, 1.8, -1.0],
                          [6.0, -6.0, 0.7, 1.8, 0.6, 1.7, 2.0], [3.0, 2.0, 0.5, 0.9, 0.8, 1.7, 0.3]],
                         dtype=torch.float64)
    targets = [{"labels": torch.tensor([0, 1, 2]), "boxes": boxes[:3]},
               {"labels": torch.tensor([1]), "boxes": boxes[3:]}]
    for t in targets:
        t["codes"] = coder.encode(t["boxes"])
    cfg = ContrastConfig(enabled=True, contrast=False, **contrast)
    torch.manual_seed(0)
    info = make_groups(targets, cfg, coder, 3, torch.float64)
    n = len(info.noised)

    def layer(slots):
        angle = torch.rand(2, slots, generator=g, dtype=torch.float64) * 6.3
        near = torch.rand(2, slots, 6, generator=g, dtype=torch.float64) * 0.05 + info.target_codes[:, :1, :6]
        codes = torch.cat([near, angle.sin()[..., None], angle.cos()[..., None]], -1)
        return {"logits": torch.randn(2, slots, 3, generator=g, dtype=torch.float64), "codes": codes}

    online = [layer(n * info.num_slots) for _ in range(2)]
    negative = list(getattr(info, "negative", [False] * n))  # a layout without negatives: none
    groups = {"info": info, "dn_groups": list(range(n)), "online": online, "dn_negative": negative}
    outputs = {"heads": [layer(5) for _ in range(2)], "groups": groups}
    return outputs, targets, cfg, coder, info


def _criterion(cfg, coder):
    return QueryContrastCriterion(3, LossConfig(), coder, cfg)


def test_denoising_negatives_are_trained_to_background():
    outputs, targets, cfg, coder, info = _dn_setup()
    # Negatives by default (the released code's CDN): 3 positive groups, then 3 negatives.
    assert len(info.noised) == 6 and info.negative == [False] * 3 + [True] * 3
    crit = _criterion(cfg, coder)
    _, parts, _ = crit(outputs, targets, 4.0)
    m = info.num_slots
    slot_gt = torch.arange(m).repeat(6)
    negative = torch.tensor(info.negative).repeat_interleave(m)  # [6 * M]
    valid = info.valid[:, slot_gt]  # [B, 6 * M]
    # The class target: the GT's one-hot on positive copies, all zero on negatives.
    target = F.one_hot(info.labels[:, slot_gt], 3).double() * (valid & ~negative)[..., None]
    assert target[:, negative].sum() == 0
    for layer, out in enumerate(outputs["groups"]["online"]):
        focal = sigmoid_focal_loss(out["logits"], target, 0.25, 2.0) * valid[..., None]
        want = focal.sum() / (4.0 * 3)  # normalised by GTs x positive groups
        assert abs(parts[f"dn{layer}/cls"].item() - want.item()) < 1e-10
    # No box terms on negatives: moving their boxes changes nothing, their logits do.
    moved = [{**o, "codes": torch.where(negative[None, :, None], o["codes"].flip(1), o["codes"])}
             for o in outputs["groups"]["online"]]
    _, parts2, _ = crit({**outputs, "groups": {**outputs["groups"], "online": moved}}, targets, 4.0)
    for key in ("bbox", "giou"):
        assert all(parts2[f"dn{layer}/{key}"] == parts[f"dn{layer}/{key}"] for layer in range(2))
    assert parts["dn0/bbox"] > 0
    flipped = [{**o, "logits": torch.where(negative[None, :, None], o["logits"] + 3.0, o["logits"])}
               for o in outputs["groups"]["online"]]
    _, parts3, _ = crit({**outputs, "groups": {**outputs["groups"], "online": flipped}}, targets, 4.0)
    assert parts3["dn0/cls"] > parts["dn0/cls"] + 1e-3
    # Switched off: positives only, and a different loss.
    outputs_p, _, cfg_p, _, info_p = _dn_setup(dn_negatives=False)
    assert info_p.negative == [False] * 3
    total_p, _, _ = _criterion(cfg_p, coder)(outputs_p, targets, 4.0)
    total, _, _ = crit(outputs, targets, 4.0)
    assert abs(total.item() - total_p.item()) > 1e-6


@pytest.mark.parametrize("dn_weights", ["ones", "detection"])
def test_denoising_term_weights(dn_weights):
    outputs, targets, cfg, coder, _ = _dn_setup(**({} if dn_weights == "ones" else {"dn_weights": dn_weights}))
    crit = _criterion(cfg, coder)
    total, parts, _ = crit(outputs, targets, 4.0)
    assert {"dn0/cls", "dn0/bbox", "dn0/giou", "dec0/bbox"} <= set(parts)
    # The total: detection weights on the query heads; on the denoising terms 1 each (the
    # released code) or the detection weights.
    want = 0.0
    for key, v in parts.items():
        head, term = key.split("/")
        ones = head.startswith("dn") and dn_weights == "ones"
        want += v.item() if ones else crit.weighted({term: v}).item()
    assert abs(total.item() - want) < 1e-9
