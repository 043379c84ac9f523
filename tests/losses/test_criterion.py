"""ConQueR's criterion: the denoising loss (negatives trained to background, each term's own
weight), and a missing field of the model's output named at the boundary."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from conquer.config import DenoisingConfig, ModelConfig, NoisedGTConfig, QueryContrastConfig
from conquer.losses.criterion import SetCriterion
from conquer.losses.terms import sigmoid_focal_loss
from conquer.models.gt_groups import make_groups
from conquer.models.outputs import DenoisingOutput, ModelOutput, ModelOutputError
from conquer.ops.box_coder import BoxCoder
from tests.support.outputs import head


def _dn_setup(**denoising):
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
    cfg = DenoisingConfig(enabled=True, **denoising)
    torch.manual_seed(0)
    info = make_groups(targets, NoisedGTConfig(), coder, 3, torch.float64, negatives=cfg.negative_groups,
                       originals=False)
    n = len(info.noised)

    def layer(slots):
        angle = torch.rand(2, slots, generator=g, dtype=torch.float64) * 6.3
        near = torch.rand(2, slots, 6, generator=g, dtype=torch.float64) * 0.05 + info.target_codes[:, :1, :6]
        codes = torch.cat([near, angle.sin()[..., None], angle.cos()[..., None]], -1)
        return head(torch.randn(2, slots, 3, generator=g, dtype=torch.float64), codes)

    online = [layer(n * info.num_slots) for _ in range(2)]
    outputs = ModelOutput(heads=[layer(5) for _ in range(2)], gt_groups=info,
                          denoising=DenoisingOutput(online, list(info.negative)))
    return outputs, targets, cfg, coder, info


def _criterion(cfg, coder):
    return SetCriterion(ModelConfig(denoising=cfg), coder)


def _with_layers(outputs, layers):
    return dataclasses.replace(outputs, denoising=DenoisingOutput(layers, outputs.denoising.negative))


def test_denoising_negatives_are_trained_to_background():
    outputs, targets, cfg, coder, info = _dn_setup()
    # Negatives by default (the released code's CDN): 3 positive groups, then 3 negatives.
    assert len(info.noised) == 6 and info.negative == [False] * 3 + [True] * 3
    crit = _criterion(cfg, coder)
    parts = crit(outputs, targets, 4.0).terms
    m = info.num_slots
    slot_gt = torch.arange(m).repeat(6)
    negative = torch.tensor(info.negative).repeat_interleave(m)  # [6 * M]
    valid = info.valid[:, slot_gt]  # [B, 6 * M]
    # The class target: the GT's one-hot on positive copies, all zero on negatives.
    target = F.one_hot(info.labels[:, slot_gt], 3).double() * (valid & ~negative)[..., None]
    assert target[:, negative].sum() == 0
    for layer, out in enumerate(outputs.denoising.layers):
        focal = sigmoid_focal_loss(out.logits, target, 0.25, 2.0) * valid[..., None]
        want = focal.sum() / (4.0 * 3)  # normalised by GTs x positive groups
        assert abs(parts[f"dn{layer}/cls"].item() - want.item()) < 1e-10
    # No box terms on negatives: moving their boxes changes nothing, their logits do.
    moved = [dataclasses.replace(o, codes=torch.where(negative[None, :, None], o.codes.flip(1), o.codes))
             for o in outputs.denoising.layers]
    parts2 = crit(_with_layers(outputs, moved), targets, 4.0).terms
    for key in ("bbox", "giou"):
        assert all(parts2[f"dn{layer}/{key}"] == parts[f"dn{layer}/{key}"] for layer in range(2))
    assert parts["dn0/bbox"] > 0
    flipped = [dataclasses.replace(o, logits=torch.where(negative[None, :, None], o.logits + 3.0, o.logits))
               for o in outputs.denoising.layers]
    parts3 = crit(_with_layers(outputs, flipped), targets, 4.0).terms
    assert parts3["dn0/cls"] > parts["dn0/cls"] + 1e-3
    # Switched off: positives only, and a different loss.
    outputs_p, _, cfg_p, _, info_p = _dn_setup(negative_groups=False)
    assert info_p.negative == [False] * 3
    total_p = _criterion(cfg_p, coder)(outputs_p, targets, 4.0).total
    total = crit(outputs, targets, 4.0).total
    assert abs(total.item() - total_p.item()) > 1e-6


@pytest.mark.parametrize("weights", [{}, {"cls_weight": 1.0, "bbox_weight": 4.0, "giou_weight": 2.0},
                                     {"bbox_weight": 0.0}])
def test_each_denoising_term_has_its_own_weight(weights):
    outputs, targets, cfg, coder, _ = _dn_setup(**weights)
    crit = _criterion(cfg, coder)
    result = crit(outputs, targets, 4.0)
    total, parts = result.total, result.terms
    assert {"dn0/cls", "dn0/bbox", "dn0/giou", "dec0/bbox"} <= set(parts)
    # The total: the detection weights (model.loss) on the query heads, model.denoising's on
    # the denoising terms (1 each by default: the released code).
    dn_w = {"cls": cfg.cls_weight, "bbox": cfg.bbox_weight, "giou": cfg.giou_weight}
    loss_w = ModelConfig().loss.weights()
    want = 0.0
    for key, v in parts.items():
        head, term = key.split("/")
        want += (dn_w[term] if head.startswith("dn") else loss_w[term]) * v.item()
    assert abs(total.item() - want) < 1e-9


@pytest.mark.parametrize("field", ["denoising", "query_contrast"])
def test_a_missing_field_of_the_model_output_is_named(field):
    """ConQueR's criterion asks the output for what its config needs: without it, one error naming the field."""
    outputs, targets, cfg, coder, _ = _dn_setup()
    model = ModelConfig(denoising=cfg, query_contrast=QueryContrastConfig(enabled=field == "query_contrast"))
    crit = SetCriterion(model, coder)
    if field == "denoising":
        outputs = dataclasses.replace(outputs, denoising=None)
    section = "denoising" if field == "denoising" else "query_contrast"
    with pytest.raises(ModelOutputError, match=f"lacks {field} \\(model\\.{section}"):
        crit(outputs, targets, 4.0)
