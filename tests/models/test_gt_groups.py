"""The noised GT groups: the noise stays in its bounds (negatives beyond the positives), labels
and padding, the groups' attention mask."""

from __future__ import annotations

import math

import pytest
import torch

from conquer.config import NoisedGTConfig
from conquer.models.gt_groups import group_attention_mask, make_groups, noise_boxes
from conquer.ops.box_coder import BoxCoder


def _groups(targets, coder, dtype, negatives=True, originals=False, **noise):
    return make_groups(targets, NoisedGTConfig(**noise), coder, 3, dtype, negatives=negatives, originals=originals)


def _local(shift_xy, heading):
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([shift_xy[..., 0] * c + shift_xy[..., 1] * s, -shift_xy[..., 0] * s + shift_xy[..., 1] * c], -1)


@pytest.mark.parametrize("mode", ["dn_detr", "corners"])
def test_box_noise_stays_in_its_bounds(mode):
    g = torch.Generator().manual_seed(0)
    boxes = torch.tensor([[10.0, -5.0, 1.0, 4.5, 2.0, 1.6, 0.7], [0.0, 3.0, 0.9, 0.8, 0.7, 1.8, -2.5]],
                         dtype=torch.float64)
    boxes = boxes.repeat(500, 1)
    cfg = NoisedGTConfig(box_noise=mode, box_noise_scale=0.4, heading_noise_turns=0.04)
    noised = noise_boxes(boxes, cfg, g)
    size = boxes[:, 3:6]
    local = _local(noised[:, :2] - boxes[:, :2], boxes[:, 6])
    shift = torch.cat([local, noised[:, 2:3] - boxes[:, 2:3]], 1)
    dh = noised[:, 6] - boxes[:, 6]
    assert dh.abs().max() <= 0.04 * 2 * math.pi + 1e-9 and dh.abs().max() > 0.2
    if mode == "dn_detr":
        assert (shift.abs() <= 0.2 * size + 1e-9).all()
        ratio = noised[:, 3:6] / size
        assert ratio.min() >= 0.6 - 1e-9 and ratio.max() <= 1.4 + 1e-9 and ratio.max() > 1.3
    else:  # each face moved by at most 0.4 * size / 2
        lo = shift - noised[:, 3:6] / 2 + size / 2
        hi = shift + noised[:, 3:6] / 2 - size / 2
        assert (lo.abs() <= 0.2 * size + 1e-9).all() and (hi.abs() <= 0.2 * size + 1e-9).all()
        assert lo.abs().max() > 0.15 * size.min()


def test_groups_labels_and_padding():
    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    targets = [{"labels": torch.tensor([0, 1, 2] * 100), "boxes": torch.tensor([[1.0, 2.0, 0.5, 2, 1, 1, 0.3]] * 300)},
               {"labels": torch.tensor([1]), "boxes": torch.tensor([[3.0, 2.0, 0.5, 2, 1, 1, 0.3]])}]
    torch.manual_seed(0)
    groups = _groups(targets, coder, torch.float32, groups=3, label_flip_prob=0.5)
    # T positives, then their T negative twins (each in its positive's attention block).
    assert groups.codes.shape == (2, 6, 300, 8) and groups.noised == [True] * 6
    assert groups.negative == [False] * 3 + [True] * 3 and groups.block == [0, 1, 2, 0, 1, 2]
    assert groups.valid[1].sum() == 1 and groups.valid[0].all()
    noisy = groups.cls_part[0].argmax(-1)  # [6, 300]: negatives get label noise too
    changed = (noisy != targets[0]["labels"]).float().mean().item()
    assert abs(changed - 0.5 * 2 / 3) < 0.05  # a flip draws any of the 3 classes
    with_original = _groups(targets, coder, torch.float64, originals=True)
    assert with_original.noised == [True] * 6 + [False] and with_original.block == [0, 1, 2, 0, 1, 2, 3]
    assert torch.allclose(with_original.codes[:, 6], with_original.target_codes)
    positives_only = _groups(targets, coder, torch.float32, negatives=False)
    assert positives_only.noised == [True] * 3 and positives_only.negative == [False] * 3
    assert _groups([{"labels": torch.zeros(0, dtype=torch.long), "boxes": torch.zeros(0, 7)}], coder,
                   torch.float32) is None


def test_attention_mask():
    mask = group_attention_mask(4, 2, 3, torch.device("cpu"))
    assert mask.shape == (10, 10)
    assert not mask[:4, :4].any() and mask[:4, 4:].all() and mask[4:, :4].all()
    assert not mask[4:7, 4:7].any() and mask[4:7, 7:].all() and not mask[7:, 7:].any()


@pytest.mark.parametrize("mode", ["dn_detr", "corners"])
def test_denoising_negatives_are_noised_beyond_the_positives(mode):
    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    boxes = torch.tensor([[10.0, -5.0, 1.0, 4.5, 2.0, 1.6, 0.7], [0.0, 3.0, 0.9, 0.8, 0.7, 1.8, -2.5]],
                         dtype=torch.float64).repeat(200, 1)
    torch.manual_seed(0)
    groups = _groups([{"labels": torch.zeros(len(boxes), dtype=torch.long), "boxes": boxes}], coder, torch.float64,
                     box_noise=mode, box_noise_scale=0.4, heading_noise_turns=0.04)
    assert groups.codes.shape[1] == 6 and groups.negative == [False] * 3 + [True] * 3
    noised = coder.decode(groups.codes[0])  # [6, N, 7]
    size = boxes[:, 3:6]
    local = _local(noised[..., :2] - boxes[:, :2], boxes[:, 6])
    shift = torch.cat([local, noised[..., 2:3] - boxes[:, 2:3]], -1)
    dh = torch.remainder(noised[..., 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    turn = 0.04 * 2 * math.pi
    pos, neg = slice(0, 3), slice(3, 6)
    assert dh[pos].abs().max() <= turn + 1e-9
    assert dh[neg].abs().min() >= turn - 1e-9 and dh[neg].abs().max() <= 2 * turn + 1e-9
    if mode == "dn_detr":  # centre shift in [0.2, 0.4) x size per axis, size ratio 1 +/- [0.4, 0.8)
        assert (shift[pos].abs() <= 0.2 * size + 1e-9).all()
        assert (shift[neg].abs() >= 0.2 * size - 1e-9).all() and (shift[neg].abs() <= 0.4 * size + 1e-9).all()
        r = (noised[..., 3:6] / size - 1).abs()
        assert r[pos].max() <= 0.4 + 1e-9 and r[neg].min() >= 0.4 - 1e-9 and r[neg].max() <= 0.8 + 1e-9
    else:  # each face moved by [0.2, 0.4) x size
        lo = (shift - noised[..., 3:6] / 2 + size / 2).abs()
        hi = (shift + noised[..., 3:6] / 2 - size / 2).abs()
        assert (lo[pos] <= 0.2 * size + 1e-9).all() and (hi[pos] <= 0.2 * size + 1e-9).all()
        for face in (lo[neg], hi[neg]):
            assert (face >= 0.2 * size - 1e-9).all() and (face <= 0.4 * size + 1e-9).all()
