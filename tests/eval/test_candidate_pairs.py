"""The eval's candidate pairs: the compiled search against the numpy path, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

import conquer.ops.iou3d as iou3d
from conquer.eval.candidate_pairs import _box_extras, candidate_pairs
from conquer.ops.boxes import box_corners_bev
from tests.support.stress_frames import random_frames


def _class_arrays(d: dict, code: int) -> tuple:
    pm, gm = d["pd_type"] == code, d["gt_type"] == code
    return (d["pd_box"][pm].astype(np.float64), d["pd_frame"][pm], d["gt_box"][gm].astype(np.float64),
            d["gt_frame"][gm])


@pytest.mark.parametrize("floor", [0.5, 0.7, 0.0])
def test_the_compiled_search_gives_the_numpy_paths_pairs(monkeypatch, floor):
    assert iou3d.pair_kernel() is not None, "the compiled overlap kernel is not built"
    d = random_frames(600, seed=3)
    # Degenerate and coincident boxes: a thin one, a copy of a GT, one turned by 90 degrees.
    d["pd_box"][::41, 5] = 0.005
    gt_of = np.minimum(np.searchsorted(d["gt_frame"], d["pd_frame"][::37]), len(d["gt_frame"]) - 1)
    ok = d["gt_frame"][gt_of] == d["pd_frame"][::37]
    d["pd_box"][::37][ok] = d["gt_box"][gt_of[ok]]
    d["pd_box"][::53, 6] += np.pi / 2
    for code in (1, 2, 4):
        args = (*_class_arrays(d, code), floor)
        compiled = candidate_pairs(*args)
        with monkeypatch.context() as m:
            m.setattr(iou3d, "_KERNEL", None)
            plain = candidate_pairs(*args)
        assert len(plain.pd) > 100
        for c, p in zip(compiled, plain):
            np.testing.assert_array_equal(c, p)
            assert c.dtype == p.dtype


def test_box_extras_are_the_numpy_functions_bits():
    d = random_frames(200, seed=4)
    box = d["pd_box"].astype(np.float64)
    ext, corner = _box_extras(box)
    hx, hy = iou3d.half_extents(box)
    np.testing.assert_array_equal(ext, np.c_[hx, hy, np.hypot(box[:, 3], box[:, 4]) / 2])
    np.testing.assert_array_equal(corner, box_corners_bev(box).reshape(-1, 8))


def test_the_kernel_refuses_inconsistent_ranges():
    kernel = iou3d.pair_kernel()
    box = np.zeros((2, 7))
    ext, corner = _box_extras(box)
    out = np.empty(4, np.int64), np.empty(4, np.int64), np.empty(4, np.float32)
    with pytest.raises(ValueError, match="inconsistent"):
        kernel.frame_pairs(box, ext, corner, box, ext, corner, np.arange(2), np.array([0, 0]), np.array([3, 2]), 0,
                           0.5, *out)
    with pytest.raises(ValueError, match="int64"):
        kernel.frame_pairs(box, ext, corner, box, ext, corner, np.arange(2, dtype=np.int32), np.array([0, 0]),
                           np.array([2, 2]), 0, 0.5, *out)
