"""WOD detection metrics (AP / APH at LEVEL_1 and LEVEL_2), reproducing the official C++ metric.

Semantics (``waymo_open_dataset/metrics``: detection_metrics.cc, matcher.cc, iou.cc,
metrics_utils.cc), checked against the official op by ``tests/reference/
test_metrics_parity.py``:

- For each frame and class, and each of the score cutoffs (0.00, 0.01, ..., 0.99, 1.0,
  compared as float32 ``score >= cutoff``): Hungarian matching maximising the sum of
  ``round(IoU * 1e6)`` over pairs with IoU >= the class threshold. IoU is the 3D
  rotated IoU computed in float64 from the float32 boxes, then stored as float32.
- TP: a matched prediction whose heading accuracy ``1 - |dtheta| / pi`` (dtheta folded
  into [0, pi]) is > 0; a match with accuracy exactly 0 counts as neither TP nor FP,
  but its GT is matched. FP: an unmatched prediction. FN at level L: an unmatched GT of
  effective level <= L. At LEVEL_1 a prediction matched to a LEVEL_2 GT is still a TP.
- Counts are summed over frames; P = TP / (TP + FP) (0 if no predictions),
  P_H = sum(heading accuracy) / (TP + FP), R = TP / (TP + FN); P = 1 where R = 0.
  AP is the area under the monotone precision envelope over recall, with extra points
  every 0.05 recall, by the trapezoid rule; APH the same with P_H.

Speed: instead of one Hungarian problem per frame, class and cutoff (~3M for a WOD
val split), matching is solved per connected component of the "IoU >= threshold"
graph. A component with one GT (the vast majority) is solved for all cutoffs at once:
at a cutoff, the GT's match is the best-IoU prediction among those above it, a
running argmax over the component's predictions sorted by score. Components with
several GTs (crowds) solve the assignment (the IoU-weighted maximum matching, as the
official Hungarian matcher) once per distinct set of active predictions
(:mod:`conquer.eval.crowd_matching`: 5,643 solves at 40k frames, in one compiled call).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from conquer.eval.average_precision import (
    SCORE_CUTOFFS,
    ClassCounts,
    cutoffs_passed,
)
from conquer.eval.candidate_pairs import Pairs, best_gt, candidate_pairs
from conquer.eval.crowd_matching import Crowds, crowd_matches
from conquer.eval.cutoff_tally import CutoffTally, MatchRanges

MAX_IOU_QUANT = 1_000_000


#: A box with at most this many lidar points is LEVEL_2 (unless the rule below keeps its label).
LEVEL2_MAX_POINTS = 5


def effective_level(difficulty: np.ndarray, num_points: np.ndarray) -> np.ndarray:
    """WOD's effective level: 2 if labelled LEVEL_2 or <= 5 points, else 1."""
    difficulty = np.asarray(difficulty)
    num_points = np.asarray(num_points)
    return np.where((difficulty == 2) | (num_points <= LEVEL2_MAX_POINTS), 2, 1).astype(np.int64)


def official_levels(difficulty: np.ndarray, num_points: np.ndarray) -> np.ndarray:
    """The official tool's level (``compute_detection_metrics_main.cc``): a LEVEL_1 / LEVEL_2 label as
    given, else LEVEL_2 for <= 5 points. It differs from :func:`effective_level` only for a box labelled
    LEVEL_1 with <= 5 points."""
    by_points = np.where(np.asarray(num_points) <= LEVEL2_MAX_POINTS, 2, 1)
    return np.where(np.isin(difficulty, (1, 2)), difficulty, by_points).astype(np.int64)


def heading_accuracy(pd_heading: np.ndarray, gt_heading: np.ndarray) -> np.ndarray:
    """``1 - |dtheta| / pi`` with both headings wrapped to [-pi, pi) and dtheta folded to [0, pi]."""
    pd = np.mod(np.asarray(pd_heading, np.float64) + np.pi, 2 * np.pi) - np.pi
    gt = np.mod(np.asarray(gt_heading, np.float64) + np.pi, 2 * np.pi) - np.pi
    # The official code keeps the wrapped headings in float32.
    diff = np.abs(pd.astype(np.float32).astype(np.float64) - gt.astype(np.float32).astype(np.float64))
    diff = np.where(diff > np.pi, 2 * np.pi - diff, diff).astype(np.float32).astype(np.float64)
    return np.clip(1.0 - diff / np.pi, 0.0, 1.0).astype(np.float32)


def _quantize(iou32: np.ndarray) -> np.ndarray:
    """``std::round(iou * kMaxIoU)`` in float32 (round half away from zero)."""
    x = iou32.astype(np.float32) * np.float32(MAX_IOU_QUANT)
    return np.floor(x + np.float32(0.5)).astype(np.int64)


@dataclass
class Matching:
    """One class's matching over all frames: the counts, the pairs it scored, each prediction's match at
    the lowest cutoff, and the solve (edges, components, match ranges: what a subset's matching reuses)."""

    counts: ClassCounts
    pairs: Pairs  # every pair with IoU > 0 among those whose IoU upper bound reached the IoU of interest
    pd_match: np.ndarray  # [N] int64 GT index matched at the lowest cutoff, -1 if none
    solved: Solved

    @cached_property
    def _best(self) -> tuple[np.ndarray, np.ndarray]:
        return best_gt(self.pairs, len(self.pd_match))

    @property
    def pd_iou(self) -> np.ndarray:
        """[N] float32 best IoU of each prediction to any GT of the class in its frame (0 if none)."""
        return self._best[0]

    @property
    def pd_best_gt(self) -> np.ndarray:
        """[N] int64 index of that best-overlapping GT, -1 if none."""
        return self._best[1]


@dataclass
class _Edges:
    """The matchable pairs [E] (IoU >= the class threshold): indices, quantized IoU, heading accuracy."""

    pd: np.ndarray
    gt: np.ndarray
    weight: np.ndarray  # round(IoU * 1e6), what the matching maximises
    ha: np.ndarray  # float32 heading accuracy of the pair

    def take(self, index: np.ndarray | slice) -> _Edges:
        return _Edges(self.pd[index], self.gt[index], self.weight[index], self.ha[index])


@dataclass
class Solved:
    """A matching's solve: the edges [E], each edge's component and each GT's (node labels: predictions
    0..n_pd-1, then GTs), and the match ranges of the single-GT components and of the crowds."""

    edges: _Edges
    edge_comp: np.ndarray
    gt_comp: np.ndarray
    single: MatchRanges
    multi: MatchRanges


def class_counts(
    pd_box: np.ndarray,
    pd_score: np.ndarray,
    pd_frame: np.ndarray,
    gt_box: np.ndarray,
    gt_frame: np.ndarray,
    gt_level: np.ndarray,
    iou_threshold: float,
    cutoffs: np.ndarray = SCORE_CUTOFFS,
    min_iou_of_interest: float | None = None,
    groups: tuple[np.ndarray, np.ndarray, int] | None = None,
) -> Matching:
    """Per-cutoff TP / FP / FN / heading-accuracy sums of one class over all frames, and the matching.

    Boxes are [N, 7] (x, y, z, length, width, height, heading), frames integer codes,
    ``gt_level`` effective levels (1 or 2; GTs without points already removed).
    Exact IoU is only computed for pairs whose cheap upper bound (axis-aligned overlap of
    the rotated footprints x z overlap) reaches ``min_iou_of_interest`` (default: the
    matching threshold; lower IoUs cannot change the matching).
    ``groups = (pd group, gt group, n_groups)`` (integer codes; every frame's boxes in
    one group) counts per group, see :class:`ClassCounts`.
    """
    # Boxes as float32 (what the official metric holds), widened only where IoUs are computed.
    pd_box, gt_box = np.asarray(pd_box, np.float32), np.asarray(gt_box, np.float32)
    score = np.asarray(pd_score, np.float32)
    n_pd, n_gt = len(pd_box), len(gt_box)
    # Number of cutoffs each prediction passes: it is active at cutoff j iff j < active_until.
    active_until = cutoffs_passed(score, cutoffs)
    if groups is None:
        pd_group, gt_group, n_groups = np.zeros(n_pd, np.int64), np.zeros(n_gt, np.int64), 1
    else:
        pd_group, gt_group, n_groups = np.asarray(groups[0], np.int64), np.asarray(groups[1], np.int64), int(groups[2])
    floor = iou_threshold if min_iou_of_interest is None else min(iou_threshold, min_iou_of_interest)
    pairs = candidate_pairs(pd_box, np.asarray(pd_frame), gt_box, np.asarray(gt_frame), floor)
    pd_match = np.full(n_pd, -1, dtype=np.int64)
    solved = _solve(_edges(pairs, pd_box, gt_box, iou_threshold), n_pd, n_gt, score, active_until, pd_match)
    tally = CutoffTally.zeros(n_groups, len(cutoffs))
    tally.add(solved.single, gt_group, gt_level)
    tally.add(solved.multi, gt_group, gt_level)
    counts = tally.counts(pd_group, active_until, gt_group, gt_level)
    return Matching(counts.total() if groups is None else counts, pairs, pd_match, solved)


def _solve(edges: _Edges, n_pd: int, n_gt: int, score: np.ndarray, active_until: np.ndarray,
           pd_match: np.ndarray) -> Solved:
    """The matching of ``edges`` at every cutoff, component by component; fills ``pd_match``."""
    comp, gt_comp, single = _components(edges, n_pd, n_gt)
    args = (score, active_until, pd_match)
    return Solved(edges, comp, gt_comp, _single_gt_components(edges.take(single), comp[single], *args),
                  _multi_gt_components(edges.take(~single), comp[~single], *args))


def subset_counts(matching: Matching, pd_score: np.ndarray, pd_group: np.ndarray, gt_group: np.ndarray,
                  n_groups: int, gt_level: np.ndarray, cutoffs: np.ndarray = SCORE_CUTOFFS) -> ClassCounts:
    """Per-group counts of the matching restricted to the pairs within a group (``pd_group`` [N],
    ``gt_group`` [M] codes; the range breakdown's shards), from ``matching`` of all the pairs: equal, bit
    for bit, to :func:`class_counts` of each group's boxes alone.

    A component whose edges all lie within one group is the same problem there: its match ranges are
    reused. Only the components with an edge across groups are solved again, on their edges within."""
    score = np.asarray(pd_score, np.float32)
    active_until = cutoffs_passed(score, cutoffs)
    n_pd, n_gt = len(score), len(gt_group)
    full = matching.solved
    e = full.edges
    inside = pd_group[e.pd] == gt_group[e.gt]
    mixed = np.zeros(n_pd + n_gt, dtype=bool)
    mixed[full.edge_comp[~inside]] = True
    again = _solve(e.take(inside & mixed[full.edge_comp]), n_pd, n_gt, score, active_until,
                   np.full(n_pd, -1, dtype=np.int64))
    tally = CutoffTally.zeros(n_groups, len(cutoffs))
    # The ranges in the order a matching of the pairs within adds them (float sums as they were).
    for kind in ("single", "multi"):
        reused, redone = getattr(full, kind), getattr(again, kind)
        comp = full.gt_comp[reused.gt]
        pure = ~mixed[comp]
        tally.add(MatchRanges.merged([(reused.take(pure), comp[pure]), (redone, again.gt_comp[redone.gt])]),
                  gt_group, gt_level)
    return tally.counts(pd_group, active_until, gt_group, gt_level)


def _edges(pairs: Pairs, pd_box: np.ndarray, gt_box: np.ndarray, iou_threshold: float) -> _Edges:
    """The pairs that can match (IoU >= the class threshold), weighted as the official matcher."""
    edge = pairs.iou >= np.float32(iou_threshold)
    pi, gi, iou = pairs.pd[edge], pairs.gt[edge], pairs.iou[edge]
    return _Edges(pi, gi, _quantize(iou), heading_accuracy(pd_box[pi, 6], gt_box[gi, 6]))


def connected_labels(u: np.ndarray, v: np.ndarray, n_nodes: int) -> np.ndarray:
    """Each node's connected component [n_nodes] (its smallest node index) in the undirected graph of edges
    ``u[i] - v[i]``.

    Hooking and pointer jumping over the edge arrays (each round hooks every edge's larger root under
    its smaller one, then compresses the trees to roots): a few rounds, as the eval's graphs are many
    small components. By hand rather than ``scipy.sparse.csgraph.connected_components`` (the same
    partition): importing scipy.sparse costs ~0.17 s, ~6% of a whole eval at WOD-val scale.
    """
    parent = np.arange(n_nodes)
    while True:
        ru, rv = parent[u], parent[v]
        lo, hi = np.minimum(ru, rv), np.maximum(ru, rv)
        apart = lo != hi
        if not apart.any():
            return parent
        np.minimum.at(parent, hi[apart], lo[apart])  # hi is a root: it joins a smaller root
        while True:
            up = parent[parent]
            if np.array_equal(up, parent):
                break
            parent = up


def _components(edges: _Edges, n_pd: int, n_gt: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each edge's connected component of the bipartite graph (predictions, then GTs) [E], each GT's
    [n_gt], and whether the edge's component has a single GT [E]."""
    comp = connected_labels(edges.pd, n_pd + edges.gt, n_pd + n_gt)
    gt_comp = comp[n_pd:]
    # A mask, not np.unique: unique hashes or sorts its E edges, a mask is one pass (~0.1 s a class at WOD-val scale).
    has_edge = np.zeros(n_gt, dtype=bool)
    has_edge[edges.gt] = True
    gts_per_comp = np.bincount(gt_comp[has_edge], minlength=n_pd + n_gt)
    edge_comp = gt_comp[edges.gt]
    return edge_comp, gt_comp, gts_per_comp[edge_comp] == 1


def _by_component_then_score(comp: np.ndarray, score: np.ndarray, pd: np.ndarray) -> np.ndarray:
    """The order [E] of edges by component, then score descending, then prediction index.

    One stable sort of a packed int64 key (component, then the float32 score's bits mapped to an
    unsigned key that orders as the value, reversed) over edges already by prediction: ~25x faster than
    ``np.lexsort`` of the three keys at WOD-val scale, as the edges come nearly sorted by component.
    """
    score = np.asarray(score, np.float32) + np.float32(0.0)  # -0.0 as 0.0, as the lexsort compares them
    if np.isnan(score).any():  # NaN has no place in the bit order: the lexsort's
        return np.lexsort((pd, -score.astype(np.float64), comp))
    base = None if np.all(pd[1:] >= pd[:-1]) else np.argsort(pd, kind="stable")
    if base is not None:
        comp, score = comp[base], score[base]
    bits = score.view(np.uint32).astype(np.int64)
    ordered = np.where(bits >= 0x80000000, 0xFFFFFFFF - bits, bits + 0x80000000)  # negatives below positives
    order = np.argsort((comp.astype(np.int64) << 32) | (0xFFFFFFFF - ordered), kind="stable")
    return order if base is None else base[order]


_NO_RANGES = MatchRanges(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


def _single_gt_components(edges: _Edges, comp: np.ndarray, score: np.ndarray, active_until: np.ndarray,
                          pd_match: np.ndarray) -> MatchRanges:
    """Components with one GT, all cutoffs at once: at a cutoff the GT's match is the
    best-IoU prediction among those above it, a running argmax over the component's
    predictions sorted by score. The match ranges, by component; fills ``pd_match`` at the lowest cutoff."""
    if not len(edges.pd):
        return _NO_RANGES
    order = _by_component_then_score(comp, score[edges.pd], edges.pd)
    e, c = edges.take(order), comp[order]
    starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(c)]))
    # Running argmax of the weight within each component (first best wins ties).
    key = group.astype(np.float64) * (MAX_IOU_QUANT + 1) + e.weight
    run = np.maximum.accumulate(key)
    is_new_best = key > np.r_[-1.0, run[:-1]]
    best_pos = np.maximum.accumulate(np.where(is_new_best, np.arange(len(c)), 0))
    # Prefix k (positions start..k) is the active set for cutoffs in
    # [active_until(next), active_until(this)).
    hi = active_until[e.pd]
    nxt = np.r_[hi[1:], 0]
    last_in_group = np.r_[c[1:] != c[:-1], True]
    lo = np.where(last_in_group, 0, nxt)
    keep = hi > lo
    bp = best_pos[keep]
    lo_k, hi_k = lo[keep], hi[keep]
    gt = e.gt[bp]
    at0 = lo_k == 0
    pd_match[e.pd[bp[at0]]] = gt[at0]
    return MatchRanges(gt, lo_k, hi_k, e.ha[bp])


def _multi_gt_components(edges: _Edges, comp: np.ndarray, score: np.ndarray, active_until: np.ndarray,
                         pd_match: np.ndarray) -> MatchRanges:
    """Components with several GTs (crowds): an assignment per distinct set of active predictions
    (:mod:`conquer.eval.crowd_matching`). The match ranges, by crowd; fills ``pd_match`` at the lowest cutoff."""
    if not len(edges.pd):
        return _NO_RANGES
    m = crowd_matches(Crowds.of_edges(edges.pd, edges.gt, edges.weight, edges.ha, comp, score, active_until))
    at0 = m.lo == 0
    pd_match[m.pd[at0]] = m.gt[at0]
    return MatchRanges(m.gt, m.lo, m.hi, m.ha)
