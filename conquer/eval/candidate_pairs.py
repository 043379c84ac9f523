"""The matching's candidate pairs: (prediction, GT) pairs of one class in the same frame whose 3D IoU
can reach a floor, with their exact IoU, found block by block on threads (:mod:`conquer.eval.blocks`).

Pairs are cut in three steps, each cheaper than the next: the same frame (a searchsorted into the GTs
sorted by frame), BEV circles that touch, an upper bound of the IoU (the footprints' axis-aligned
overlap); only the pairs left get the exact rotated IoU (:func:`conquer.ops.iou3d.iou_3d_pairs`).
Where the compiled kernel is built, the last three steps run in it pair by pair, from the same per-box
corners, extents and radii and with the same arithmetic: the same pairs and bits, ~10x faster.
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
    lo = np.searchsorted(sorted_gt_frame, pd_frame, side="left")
    hi = np.searchsorted(sorted_gt_frame, pd_frame, side="right")
    pd_idx, at = expand_ranges(lo, hi - lo)
    return pd_idx, gt_order[at]


#: Predictions per block of the candidate search (with their frames' GTs: ~10x as many pairs).
_BLOCK_PREDICTIONS = 4096
#: The same for the compiled search: no per-pair arrays, so blocks only bound its output buffers.
_KERNEL_BLOCK_PREDICTIONS = 65536


def _box_extras(box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per box, what the compiled search reads besides the box: (half extent x, half extent y, BEV circle
    radius) [N, 3] and the BEV corners [N, 8], all float64.

    The bits of :func:`conquer.ops.iou3d.half_extents` and :func:`conquer.ops.boxes.box_corners_bev`, from
    one cosine and sine a box: a corner's offset is ``+-(l/2) c -+ (w/2) s``, and negating a sum is exact,
    so the four corners need two sums an axis.
    """
    c, s = np.cos(box[:, 6]), np.sin(box[:, 6])
    hl, hw = box[:, 3] / 2.0, box[:, 4] / 2.0
    hlc, hls, hwc, hws = hl * c, hl * s, hw * c, hw * s
    ext = np.empty((len(box), 3))
    ext[:, 0] = np.abs(hlc) + np.abs(hws)
    ext[:, 1] = np.abs(hls) + np.abs(hwc)
    ext[:, 2] = np.hypot(box[:, 3], box[:, 4]) / 2
    corner = np.empty((len(box), 8))
    x_off = (hlc - hws, -(hlc + hws), -(hlc - hws), hlc + hws)
    y_off = (hls + hwc, -(hls - hwc), -(hls + hwc), hls - hwc)
    for k in range(4):  # the corners counter-clockwise from front-left, as box_corners_bev
        corner[:, 2 * k] = x_off[k] + box[:, 0]
        corner[:, 2 * k + 1] = y_off[k] + box[:, 1]
    return ext, corner


def _compiled_pairs(kernel, pd_box: np.ndarray, pd_frame: np.ndarray, gt_box: np.ndarray, gt_frame: np.ndarray,
                    gt_order: np.ndarray, floor: float) -> Pairs:
    """:func:`candidate_pairs` with the compiled kernel (``gt_*`` sorted by frame, ``gt_order`` their rows)."""
    gt_sorted = np.ascontiguousarray(gt_box[gt_order])
    gt_ext, gt_corner = _box_extras(gt_sorted)
    gt_rows = np.ascontiguousarray(gt_order, dtype=np.int64)
    lo_all = np.searchsorted(gt_frame, pd_frame, side="left").astype(np.int64)
    hi_all = np.searchsorted(gt_frame, pd_frame, side="right").astype(np.int64)

    def block(start: int) -> Pairs:
        stop = min(start + _KERNEL_BLOCK_PREDICTIONS, len(pd_box))
        box = np.ascontiguousarray(pd_box[start:stop])
        ext, corner = _box_extras(box)
        lo, hi = lo_all[start:stop], hi_all[start:stop]
        cap = int((hi - lo).sum())
        out_pd, out_gt, out_iou = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float32)
        n = kernel.frame_pairs(box, ext, corner, gt_sorted, gt_ext, gt_corner, gt_rows, lo, hi, 0, floor - 1e-4,
                               out_pd, out_gt, out_iou)
        return Pairs(out_pd[:n] + start, out_gt[:n].copy(), out_iou[:n].copy())

    parts = map_blocks(block, range(0, max(len(pd_box), 1), _KERNEL_BLOCK_PREDICTIONS))
    return Pairs(*(np.concatenate(c) for c in zip(*parts)))


def candidate_pairs(pd_box: np.ndarray, pd_frame: np.ndarray, gt_box: np.ndarray, gt_frame: np.ndarray,
                     floor: float) -> Pairs:
    """Pairs in the same frame whose BEV circles touch and whose IoU upper bound reaches
    ``floor``, with their exact IoU; those with IoU > 0 (boxes [N, 7] float64). In blocks of
    predictions, on threads (:mod:`conquer.eval.blocks`)."""
    gt_order = np.argsort(gt_frame, kind="stable")
    sorted_gt_frame = gt_frame[gt_order]
    kernel = pair_kernel()
    if kernel is not None:
        return _compiled_pairs(kernel, pd_box, pd_frame, gt_box, sorted_gt_frame, gt_order, floor)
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
