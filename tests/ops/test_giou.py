from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from conquer.ops.boxes import box_corners_bev
from conquer.ops.giou import giou_3d, pairwise_giou_3d


def _pairs(n=500, seed=0):
    rng = np.random.default_rng(seed)
    a = np.concatenate([rng.uniform(-2, 2, (n, 3)), rng.uniform(0.3, 5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    b = a + np.concatenate([rng.normal(0, 1.0, (n, 3)), rng.normal(0, 0.5, (n, 3)).clip(-0.25, None),
                            rng.normal(0, 0.8, (n, 1))], 1)
    return torch.tensor(a), torch.tensor(b)


def test_rotated_iou_part_against_shapely_and_enclosure_contains_hull():
    a, b = _pairs()
    giou, iou = giou_3d(a, b, "rotated")
    pa, pb = shapely.polygons(box_corners_bev(a.numpy())), shapely.polygons(box_corners_bev(b.numpy()))
    inter = shapely.area(shapely.intersection(pa, pb))
    an, bn = a.numpy(), b.numpy()
    z = np.clip(np.minimum(an[:, 2] + an[:, 5] / 2, bn[:, 2] + bn[:, 5] / 2)
                - np.maximum(an[:, 2] - an[:, 5] / 2, bn[:, 2] - bn[:, 5] / 2), 0, None)
    vol = inter * z
    union = an[:, 3:6].prod(1) + bn[:, 3:6].prod(1) - vol
    np.testing.assert_allclose(iou.numpy(), vol / union, atol=1e-9)
    # GIoU <= IoU, and the enclosing region is at least the convex hull of both footprints.
    hull = shapely.area(shapely.convex_hull(shapely.union(pa, pb)))
    z_enc = (np.maximum(an[:, 2] + an[:, 5] / 2, bn[:, 2] + bn[:, 5] / 2)
             - np.minimum(an[:, 2] - an[:, 5] / 2, bn[:, 2] - bn[:, 5] / 2))
    giou_hull = vol / union - (hull * z_enc - union) / (hull * z_enc)
    assert np.all(giou.numpy() <= giou_hull + 1e-9) and np.all(giou.numpy() >= -1 - 1e-9)
    assert np.all(giou.numpy() <= iou.numpy() + 1e-12)


def test_identical_and_axis_aligned():
    a, _ = _pairs(50, seed=1)
    for mode in ("rotated", "axis_aligned"):
        g, i = giou_3d(a, a.clone(), mode)
        np.testing.assert_allclose(g.numpy(), 1.0, atol=1e-9)
    box = torch.tensor([[0.0, 0, 0, 2, 2, 2, 0.0]])
    far = torch.tensor([[4.0, 0, 0, 2, 2, 2, 0.0]])
    g, i = giou_3d(box, far, "axis_aligned")  # enclosing 6 x 2 x 2 = 24, union 16
    assert i.item() == 0 and g.item() == pytest.approx(-(24 - 16) / 24)
    g_rot, _ = giou_3d(box, far, "rotated")
    assert g_rot.item() == pytest.approx(g.item())


def test_gradients_flow():
    a, b = _pairs(64, seed=2)
    a.requires_grad_(True)
    g, _ = giou_3d(a, b, "rotated")
    (1 - g).sum().backward()
    assert torch.isfinite(a.grad).all() and (a.grad.abs().sum(0) > 0).all()


def test_pairwise():
    a, b = _pairs(7, seed=3)
    m = pairwise_giou_3d(a, b[:5])
    assert m.shape == (7, 5)
    np.testing.assert_allclose(m[2, 3].item(), giou_3d(a[2:3], b[3:4])[0].item(), atol=1e-12)
    # Every pair as the elementwise function computes it (the pairwise enclosing area is
    # its own code path), both modes.
    for mode in ("rotated", "axis_aligned"):
        m = pairwise_giou_3d(a, b[:5], mode)
        ia, ib = torch.arange(7).repeat_interleave(5), torch.arange(5).repeat(7)
        np.testing.assert_allclose(m.numpy(), giou_3d(a[ia], b[ib], mode)[0].reshape(7, 5).numpy(), atol=1e-12)
