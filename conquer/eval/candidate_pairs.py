"""The matching's candidate pairs: (prediction, GT) pairs of one class in the same frame whose 3D IoU
can reach a floor, with their exact IoU, found block by block on threads (:mod:`conquer.eval.blocks`).

Pairs are cut in three steps, each cheaper than the next: the same frame (a searchsorted into the GTs
sorted by frame), BEV circles that touch, an upper bound of the IoU (the footprints' axis-aligned
overlap); only the pairs left get the exact rotated IoU (:func:`conquer.ops.iou3d.iou_3d_pairs`).
Where the compiled kernel is built, the last three steps run in it pair by pair with the same arithmetic,
from the same per-box cosines, sines and radii: the same pairs and bits, ~4x faster.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from conquer.eval.blocks import map_blocks
from conquer.ops.index_ranges import expand_ranges
from conquer.ops.iou3d import iou_3d_pairs, iou_upper_bound, pair_kernel


class Pairs(NamedTuple):
    """(prediction, GT) index pairs [P] of one class, and their float32 3D IoU [P]."""

    pd: np.ndarray
    gt: np.ndarray
    iou: np.ndarray


def _frame_pairs(pd_frame: np.ndarray, sorted_gt_frame: np.ndarray, gt_order: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """All (prediction, GT) index pairs within the same frame (``sorted_gt_frame`` the GT frames sorted
    by ``gt_order``)."""
    lo, hi = frame_ranges(pd_frame, sorted_gt_frame)
    pd_idx, at = expand_ranges(lo, hi - lo)
    return pd_idx, gt_order[at]


#: Predictions per block of the candidate search (with their frames' GTs: ~10x as many pairs).
_BLOCK_PREDICTIONS = 4096
#: Same-frame pairs per block of the compiled search (at most twice this): they bound its output buffers, which
#: stay under numpy's 4 MiB huge-page size (the kernel writes a few % of them; a huge page is zeroed whole).
_KERNEL_BLOCK_PAIRS = 1 << 17


def _box_trig(box: np.ndarray) -> np.ndarray:
    """Per box [N, 7] float32, what the compiled search reads besides the box: the heading's cosine and sine
    and the BEV circle's radius [N, 3] float64, by numpy from the widened box as the numpy path computes
    them (the kernel derives extents and corners from them as numpy does, and libm's cos may differ from
    numpy's in the last bit)."""
    heading, length, width = (box[:, k].astype(np.float64) for k in (6, 3, 4))
    return np.stack([np.cos(heading), np.sin(heading), np.hypot(length, width) / 2], axis=1)


def frame_ranges(pd_frame: np.ndarray, sorted_gt_frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each prediction, the positions [lo, hi) [N] int64 of its frame's GTs in ``sorted_gt_frame``:
    from a count of GTs per frame code where the codes are dense (a gather, not a binary search a box)."""
    if not len(sorted_gt_frame) or not len(pd_frame):
        return np.zeros(len(pd_frame), np.int64), np.zeros(len(pd_frame), np.int64)
    low = min(int(pd_frame.min()), int(sorted_gt_frame[0]))
    span = max(int(pd_frame.max()), int(sorted_gt_frame[-1])) - low + 1
    if span > 4 * (len(pd_frame) + len(sorted_gt_frame)):  # sparse codes: the binary search
        return (np.searchsorted(sorted_gt_frame, pd_frame, side="left").astype(np.int64),
                np.searchsorted(sorted_gt_frame, pd_frame, side="right").astype(np.int64))
    starts = np.zeros(span + 1, np.int64)
    np.cumsum(np.bincount(sorted_gt_frame - low, minlength=span), out=starts[1:])
    at = pd_frame - low
    return starts[at], starts[at + 1]


def _compiled_pairs(kernel, pd_box: np.ndarray, pd_frame: np.ndarray, gt_box: np.ndarray, gt_frame: np.ndarray,
                    gt_order: np.ndarray, floor: float) -> Pairs:
    """:func:`candidate_pairs` with the compiled kernel (``gt_*`` sorted by frame, ``gt_order`` their rows;
    boxes float32, widened in the kernel: no float64 copy of them)."""
    pd_box = np.asarray(pd_box, np.float32)
    gt_sorted = np.ascontiguousarray(np.asarray(gt_box, np.float32)[gt_order])
    gt_trig = _box_trig(gt_sorted)
    gt_rows = np.ascontiguousarray(gt_order, dtype=np.int64)
    lo_all, hi_all = frame_ranges(pd_frame, gt_frame)

    def block(bounds: tuple[int, int]) -> Pairs:
        start, stop = bounds
        box = np.ascontiguousarray(pd_box[start:stop])
        lo, hi = lo_all[start:stop], hi_all[start:stop]
        cap = int((hi - lo).sum())
        out_pd, out_gt, out_iou = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32)
        n = kernel.frame_pairs(box, _box_trig(box), gt_sorted, gt_trig, gt_rows, lo, hi, floor - 1e-4, out_pd,
                               out_gt, out_iou)
        out_pd[:n] += start
        return Pairs(out_pd[:n], out_gt[:n], out_iou[:n])  # views: the concatenation below copies them

    parts = map_blocks(block, _pair_blocks(hi_all - lo_all, _KERNEL_BLOCK_PAIRS))
    return Pairs(*(np.concatenate(c) for c in zip(*parts)))


def _pair_blocks(pairs: np.ndarray, per_block: int) -> list[tuple[int, int]]:
    """[start, stop) blocks of predictions cut where the running count of same-frame pairs (``pairs`` [N]
    per prediction) passes a multiple of ``per_block``: each holds fewer than twice that, but for one
    prediction's own; one empty block when there are no predictions."""
    ends = np.cumsum(pairs)
    cuts = np.searchsorted(ends, np.arange(per_block, int(ends[-1]) if len(ends) else 0, per_block), side="right")
    bounds = np.unique(np.r_[0, cuts, len(pairs)])
    return [(0, 0)] if len(bounds) < 2 else list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))


def candidate_pairs(pd_box: np.ndarray, pd_frame: np.ndarray, gt_box: np.ndarray, gt_frame: np.ndarray,
                     floor: float) -> Pairs:
    """Pairs in the same frame whose BEV circles touch and whose IoU upper bound reaches
    ``floor``, with their exact IoU; those with IoU > 0 (boxes [N, 7] float32, the metric's precision: the
    arithmetic is float64 of them). In blocks of predictions, on threads (:mod:`conquer.eval.blocks`)."""
    gt_order = np.argsort(gt_frame, kind="stable")
    sorted_gt_frame = gt_frame[gt_order]
    kernel = pair_kernel()
    if kernel is not None:
        return _compiled_pairs(kernel, pd_box, pd_frame, gt_box, sorted_gt_frame, gt_order, floor)
    pd_box, gt_box = (np.asarray(b, np.float32).astype(np.float64) for b in (pd_box, gt_box))
    # The BEV circles' radii, once per box rather than per pair.
    pd_radius, gt_radius = np.hypot(pd_box[:, 3], pd_box[:, 4]) / 2, np.hypot(gt_box[:, 3], gt_box[:, 4]) / 2

    def block(start: int) -> Pairs:
        stop = min(start + _BLOCK_PREDICTIONS, len(pd_box))
        pi, gi = _frame_pairs(pd_frame[start:stop], sorted_gt_frame, gt_order)
        pi = pi + start
        if len(pi):
            d2 = (pd_box[pi, 0] - gt_box[gi, 0]) ** 2 + (pd_box[pi, 1] - gt_box[gi, 1]) ** 2
            near = d2 <= (pd_radius[pi] + gt_radius[gi]) ** 2
            pi, gi = pi[near], gi[near]
        reach = iou_upper_bound(pd_box[pi], gt_box[gi]) >= floor - 1e-4
        pi, gi = pi[reach], gi[reach]
        iou = iou_3d_pairs(pd_box[pi], gt_box[gi]).astype(np.float32)
        overlap = iou > 0
        return Pairs(pi[overlap], gi[overlap], iou[overlap])

    parts = map_blocks(block, range(0, max(len(pd_box), 1), _BLOCK_PREDICTIONS))
    return Pairs(*(np.concatenate(c) for c in zip(*parts)))


def best_gt(pairs: Pairs, n_pd: int) -> tuple[np.ndarray, np.ndarray]:
    """Each prediction's best-overlapping GT (any IoU > 0, the first of equals): (IoU [N] float32, GT index
    [N] int64, -1 if none)."""
    pi, gi, iou = pairs
    best = np.zeros(n_pd, np.float32)
    best_gt = np.full(n_pd, -1, dtype=np.int64)
    pos = iou > 0
    pi, gi, iou = pi[pos], gi[pos], iou[pos]
    if not len(pi):
        return best, best_gt
    if np.any(pi[1:] < pi[:-1]):  # candidate_pairs gives them by prediction; others are sorted here
        o = np.argsort(pi, kind="stable")
        pi, gi, iou = pi[o], gi[o], iou[o]
    # Per prediction (a run of pi), the maximum, then the first pair reaching it: linear, no sort.
    starts = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    top = np.maximum.reduceat(iou, starts)
    hit = np.flatnonzero(iou == np.repeat(top, np.diff(np.r_[starts, len(pi)])))
    first = hit[np.r_[True, pi[hit][1:] != pi[hit][:-1]]]
    best[pi[first]], best_gt[pi[first]] = iou[first], gi[first]
    return best, best_gt
