from __future__ import annotations

import numpy as np
import pytest
import shapely

from conquer.ops.boxes import box_corners_bev
from conquer.ops.iou3d import bev_intersection_area, iou_3d_pairs, iou_bev_pairs, iou_matrix


def _random_pairs(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    a = np.concatenate([rng.uniform(-2, 2, (n, 3)), rng.uniform(0.3, 5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    b = a + np.concatenate(
        [rng.normal(0, 0.8, (n, 3)), rng.normal(0, 0.5, (n, 3)).clip(-0.25, None), rng.normal(0, 0.7, (n, 1))], 1
    )
    b[:50] = a[:50]  # identical
    b[50:100, 6] = a[50:100, 6] + np.pi / 2  # same centre, rotated
    b[100:150, 3:5] = a[100:150, 3:5] * 0.3  # contained
    b[150:200, 0] += 50  # far apart
    return a, b


def _shapely_area(a, b):
    return shapely.area(shapely.intersection(shapely.polygons(box_corners_bev(a)),
                                             shapely.polygons(box_corners_bev(b))))


def test_bev_intersection_against_shapely():
    a, b = _random_pairs()
    np.testing.assert_allclose(bev_intersection_area(a, b), _shapely_area(a, b), atol=1e-9)
    assert (bev_intersection_area(a, b) > 0).mean() > 0.5


def test_iou_bev_and_3d_against_shapely():
    a, b = _random_pairs(seed=1)
    inter = _shapely_area(a, b)
    bev = inter / (a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter)
    np.testing.assert_allclose(iou_bev_pairs(a, b), bev, atol=1e-9)
    z = np.clip(
        np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
        - np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2),
        0, None,
    )
    vol = inter * z
    iou3 = vol / (a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - vol)
    np.testing.assert_allclose(iou_3d_pairs(a, b), iou3, atol=1e-9)
    np.testing.assert_allclose(iou_3d_pairs(a[:50], b[:50]), 1.0)


@pytest.mark.parametrize("dim, value", [(3, 0.01), (4, 0.005), (5, 0.01), (3, 1e6), (5, 2e6)])
def test_degenerate_boxes_have_zero_iou(dim, value):
    a = np.array([[0, 0, 0, 2.0, 1.0, 1.5, 0.3]])
    b = a.copy()
    b[0, dim] = value
    assert iou_3d_pairs(a, b)[0] == 0.0


def test_iou_matrix_matches_pairs():
    a, b = _random_pairs(200, seed=2)
    m = iou_matrix(a[:40], b[:60])
    i, j = np.meshgrid(np.arange(40), np.arange(60), indexing="ij")
    np.testing.assert_allclose(m, iou_3d_pairs(a[i.ravel()], b[j.ravel()]).reshape(40, 60), atol=1e-12)


def test_upper_bound_is_an_upper_bound():
    from conquer.ops.iou3d import iou_upper_bound

    a, b = _random_pairs(seed=3)
    ub = iou_upper_bound(a, b)
    exact = iou_3d_pairs(a, b)
    assert np.all(ub >= exact - 1e-12)
    assert (ub < 0.5).mean() > 0.3  # and it prunes


def test_the_compiled_overlap_gives_the_numpy_paths_bits(monkeypatch):
    """The compiled overlap (where built) and the numpy path agree bit for bit, shared edges, identical
    and degenerate boxes included."""
    import conquer.ops.iou3d as iou3d

    assert iou3d._KERNEL is not None, "the compiled overlap kernel is not built"
    rng = np.random.default_rng(5)
    n = 20_000
    a = np.c_[rng.normal(0, 20, (n, 2)), rng.normal(0, 1, n), rng.uniform(0.005, 5, (n, 3)), rng.uniform(-7, 7, n)]
    b = a + np.c_[rng.normal(0, 0.8, (n, 3)), rng.normal(0, 0.5, (n, 3)), rng.normal(0, 1, n)]
    b[::13] = a[::13]
    b[::17, 6] = a[::17, 6] + np.pi / 2
    b[::19, 3:5] = b[::19, 4:2:-1]
    compiled = (iou3d.iou_3d_pairs(a, b), iou3d.iou_bev_pairs(a, b))
    monkeypatch.setattr(iou3d, "_KERNEL", None)
    plain = (iou3d.iou_3d_pairs(a, b), iou3d.iou_bev_pairs(a, b))
    for c, p in zip(compiled, plain):
        assert (p > 0).sum() > n // 3
        np.testing.assert_array_equal(c, p)
