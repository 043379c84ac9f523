"""The eval's candidate pairs: the compiled search against the numpy path, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

import conquer.ops.iou3d as iou3d
from conquer.eval.candidate_pairs import candidate_pairs, frame_ranges
from tests.support.stress_frames import random_frames


def _class_arrays(d: dict, code: int) -> tuple:
    pm, gm = d["pd_type"] == code, d["gt_type"] == code
    return (d["pd_box"][pm].astype(np.float32), d["pd_frame"][pm], d["gt_box"][gm].astype(np.float32),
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


@pytest.mark.parametrize("codes", ["dense", "sparse", "negative"])
def test_frame_ranges_are_the_binary_searchs(codes):
    rng = np.random.default_rng(7)
    gt = np.sort(rng.integers(0, 50, 400))
    pd = rng.integers(0, 60, 300)
    if codes == "sparse":
        gt, pd = gt * 10_000, pd * 10_000
    if codes == "negative":
        gt, pd = gt - 25, pd - 25
    lo, hi = frame_ranges(pd, gt)
    np.testing.assert_array_equal(lo, np.searchsorted(gt, pd, side="left"))
    np.testing.assert_array_equal(hi, np.searchsorted(gt, pd, side="right"))
    assert lo.dtype == hi.dtype == np.int64


def test_the_kernel_refuses_inconsistent_ranges():
    kernel = iou3d.pair_kernel()
    box, trig = np.zeros((2, 7), np.float32), np.zeros((2, 3))
    out = np.empty(4, np.int64), np.empty(4, np.int64), np.empty(4, np.float32)
    with pytest.raises(ValueError, match="inconsistent"):
        kernel.frame_pairs(box, trig, box, trig, np.arange(2), np.array([0, 0]), np.array([3, 2]), 0.5, *out)
    with pytest.raises(ValueError, match="float32"):
        kernel.frame_pairs(box.astype(np.float64), trig, box, trig, np.arange(2), np.array([0, 0]),
                           np.array([2, 2]), 0.5, *out)
    with pytest.raises(ValueError, match="int64"):
        kernel.frame_pairs(box, trig, box, trig, np.arange(2, dtype=np.int32), np.array([0, 0]), np.array([2, 2]),
                           0.5, *out)


def test_the_compiled_search_blocks_bound_its_buffers():
    from conquer.eval.candidate_pairs import _pair_blocks

    rng = np.random.default_rng(2)
    pairs = rng.integers(0, 40, 5000)
    pairs[77] = 500  # one prediction with more than a block
    blocks = _pair_blocks(pairs, 256)
    assert blocks[0][0] == 0 and blocks[-1][1] == len(pairs)
    assert all(a[1] == b[0] and a[0] < a[1] for a, b in zip(blocks, blocks[1:]))
    assert all(pairs[s:e].sum() < 2 * 256 or e - s == 1 or 77 in range(s, e) for s, e in blocks)
    assert len(blocks) > pairs.sum() // 512
    assert _pair_blocks(np.zeros(0, np.int64), 256) == [(0, 0)]
