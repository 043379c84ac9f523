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
several GTs (crowds) run ``scipy.optimize.linear_sum_assignment`` once per distinct
set of active predictions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from conquer.ops.iou3d import iou_3d_pairs, iou_upper_bound

#: The standard WOD score cutoffs: 0.00 .. 0.99 and 1.0, as float32.
SCORE_CUTOFFS = np.array([x * 0.01 for x in range(100)] + [1.0], dtype=np.float32)
MAX_IOU_QUANT = 1_000_000
RECALL_DELTA = 0.05
LEVELS = (1, 2)


@dataclass
class ClassCounts:
    """Per-cutoff counts of one class summed over frames (arrays of length n_cutoffs).

    Counted by group (``class_counts(..., groups=...)``, e.g. one group per segment), every
    array gains a leading group axis: ``tp`` [G, n_cutoffs], ``num_gt[L]`` [G]. Matching
    is per frame, so the counts of any union of groups are the sums of theirs.
    """

    tp: np.ndarray
    fp: np.ndarray
    fn: dict[int, np.ndarray]  # by evaluated level
    sum_ha: np.ndarray
    num_gt: dict[int, int | np.ndarray]  # GTs counted at each evaluated level

    def total(self) -> "ClassCounts":
        """The counts summed over groups (itself when not grouped)."""
        if self.tp.ndim == 1:
            return self
        return ClassCounts(tp=self.tp.sum(0), fp=self.fp.sum(0), fn={L: v.sum(0) for L, v in self.fn.items()},
                           sum_ha=self.sum_ha.sum(0), num_gt={L: int(v.sum()) for L, v in self.num_gt.items()})


def effective_level(difficulty: np.ndarray, num_points: np.ndarray) -> np.ndarray:
    """WOD's effective level: 2 if labelled LEVEL_2 or <= 5 points, else 1."""
    difficulty = np.asarray(difficulty)
    num_points = np.asarray(num_points)
    return np.where((difficulty == 2) | (num_points <= 5), 2, 1).astype(np.int64)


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


def _frame_pairs(pd_frame: np.ndarray, gt_frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (prediction, GT) index pairs within the same frame."""
    order = np.argsort(gt_frame, kind="stable")
    sorted_frames = gt_frame[order]
    lo = np.searchsorted(sorted_frames, pd_frame, side="left")
    hi = np.searchsorted(sorted_frames, pd_frame, side="right")
    counts = hi - lo
    pd_idx = np.repeat(np.arange(len(pd_frame)), counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    gt_idx = order[np.repeat(lo, counts) + within]
    return pd_idx, gt_idx


def class_counts(
    pd_box: np.ndarray,
    pd_score: np.ndarray,
    pd_frame: np.ndarray,
    gt_box: np.ndarray,
    gt_frame: np.ndarray,
    gt_level: np.ndarray,
    iou_threshold: float,
    cutoffs: np.ndarray = SCORE_CUTOFFS,
    match_out: dict | None = None,
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    min_iou_of_interest: float | None = None,
    groups: tuple[np.ndarray, np.ndarray, int] | None = None,
) -> ClassCounts:
    """Per-cutoff TP / FP / FN / heading-accuracy sums of one class over all frames.

    Boxes are [N, 7] (x, y, z, length, width, height, heading), frames integer codes,
    ``gt_level`` effective levels (1 or 2; GTs without points already removed).
    Exact IoU is only computed for pairs whose cheap upper bound (axis-aligned overlap of
    the rotated footprints x z overlap) reaches ``min_iou_of_interest`` (default: the
    matching threshold; lower IoUs cannot change the matching).
    ``pairs`` = ``(pd index, gt index, float32 IoU)`` of every such pair skips the
    IoU computation (a subset's pairs are a filter of the full set's, see
    :func:`subset_pairs`); ``match_out["pairs"]`` returns them.
    With ``match_out`` (a dict), the matching at the lowest cutoff is returned in it
    as ``pd_match`` (GT index or -1 per prediction), ``pd_iou`` and ``pd_best_gt`` (the
    best IoU to any GT of the class in the frame, and that GT's index, -1 if none).
    ``groups = (pd group, gt group, n_groups)`` (integer codes; every frame's boxes in
    one group) returns the counts per group, see :class:`ClassCounts`.
    """
    pd_box = np.asarray(pd_box, np.float32).astype(np.float64)
    gt_box = np.asarray(gt_box, np.float32).astype(np.float64)
    score = np.asarray(pd_score, np.float32)
    n_cut = len(cutoffs)
    n_pd, n_gt = len(pd_box), len(gt_box)
    # Number of cutoffs each prediction passes: it is active at cutoff j iff j < active_until.
    active_until = np.searchsorted(cutoffs, score, side="right")
    if groups is None:
        pd_group, gt_group, n_groups = np.zeros(n_pd, np.int64), np.zeros(n_gt, np.int64), 1
    else:
        pd_group, gt_group, n_groups = np.asarray(groups[0], np.int64), np.asarray(groups[1], np.int64), int(groups[2])

    def diff_add(target: np.ndarray, group: np.ndarray, start: np.ndarray, stop: np.ndarray, value) -> None:
        """target[group, start:stop] += value for many ranges (difference arrays [G, n_cut + 1])."""
        np.add.at(target, (group, start), value)
        np.add.at(target, (group, stop), -np.asarray(value))

    tp_d = np.zeros((n_groups, n_cut + 1))
    ghost_d = np.zeros((n_groups, n_cut + 1))
    ha_d = np.zeros((n_groups, n_cut + 1))
    matched_d = {lvl: np.zeros((n_groups, n_cut + 1)) for lvl in LEVELS}  # matched GTs of each level

    if pairs is None:
        # Candidate pairs in the same frame whose BEV circles touch, then exact IoU.
        pi, gi = _frame_pairs(np.asarray(pd_frame), np.asarray(gt_frame))
        if len(pi):
            rp = np.hypot(pd_box[pi, 3], pd_box[pi, 4]) / 2
            rg = np.hypot(gt_box[gi, 3], gt_box[gi, 4]) / 2
            d2 = (pd_box[pi, 0] - gt_box[gi, 0]) ** 2 + (pd_box[pi, 1] - gt_box[gi, 1]) ** 2
            near = d2 <= (rp + rg) ** 2
            pi, gi = pi[near], gi[near]
        floor = iou_threshold if min_iou_of_interest is None else min(iou_threshold, min_iou_of_interest)
        reach = iou_upper_bound(pd_box[pi], gt_box[gi]) >= floor - 1e-4
        pi, gi = pi[reach], gi[reach]
        iou = iou_3d_pairs(pd_box[pi], gt_box[gi]).astype(np.float32)
        overlap = iou > 0
        pi, gi, iou = pi[overlap], gi[overlap], iou[overlap]
    else:
        pi, gi, iou = pairs
    if match_out is not None:
        match_out["pairs"] = (pi, gi, iou)
        # Each prediction's best-overlapping GT (any IoU > 0), for outcome labels.
        best = np.zeros(n_pd, np.float32)
        best_gt = np.full(n_pd, -1, dtype=np.int64)
        pos = iou > 0
        o = np.lexsort((-iou[pos].astype(np.float64), pi[pos]))
        bp, bg, bi = pi[pos][o], gi[pos][o], iou[pos][o]
        first = np.r_[True, bp[1:] != bp[:-1]] if len(bp) else np.zeros(0, bool)
        best[bp[first]], best_gt[bp[first]] = bi[first], bg[first]
        match_out["pd_iou"], match_out["pd_best_gt"] = best, best_gt
    edge = iou >= np.float32(iou_threshold)
    pi, gi, iou = pi[edge], gi[edge], iou[edge]
    weight = _quantize(iou)
    ha_pair = heading_accuracy(pd_box[pi, 6], gt_box[gi, 6])
    pd_match_low = np.full(n_pd, -1, dtype=np.int64)

    if len(pi):
        # Connected components of the bipartite graph (predictions, then GTs).
        graph = coo_matrix((np.ones(len(pi)), (pi, n_pd + gi)), shape=(n_pd + n_gt, n_pd + n_gt))
        _, comp = connected_components(graph, directed=False)
        gt_comp = comp[n_pd:]
        gts_per_comp = np.bincount(gt_comp[np.unique(gi)], minlength=comp.max() + 1)
        pair_comp = gt_comp[gi]
        single = gts_per_comp[pair_comp] == 1

        # --- Components with one GT: all cutoffs at once. ---
        sp, sg, sw, sha = pi[single], gi[single], weight[single], ha_pair[single]
        if len(sp):
            c = pair_comp[single]
            # Sort each component's edges by score (desc); ties keep prediction order.
            order = np.lexsort((sp, -score[sp].astype(np.float64), c))
            sp, sg, sw, sha, c = sp[order], sg[order], sw[order], sha[order], c[order]
            starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
            group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(c)]))
            # Running argmax of the weight within each component (first best wins ties).
            key = group.astype(np.float64) * (MAX_IOU_QUANT + 1) + sw
            run = np.maximum.accumulate(key)
            is_new_best = key > np.r_[-1.0, run[:-1]]
            best_pos = np.maximum.accumulate(np.where(is_new_best, np.arange(len(c)), 0))
            # Prefix k (positions start..k) is the active set for cutoffs in
            # [active_until(next), active_until(this)).
            hi = active_until[sp]
            nxt = np.r_[hi[1:], 0]
            last_in_group = np.r_[c[1:] != c[:-1], True]
            lo = np.where(last_in_group, 0, nxt)
            keep = hi > lo
            bp = best_pos[keep]
            lo_k, hi_k = lo[keep], hi[keep]
            real_tp = sha[bp] > 0
            grp = gt_group[sg[bp]]
            diff_add(tp_d, grp, lo_k, hi_k, real_tp.astype(np.float64))
            diff_add(ghost_d, grp, lo_k, hi_k, (~real_tp).astype(np.float64))
            diff_add(ha_d, grp, lo_k, hi_k, np.where(real_tp, sha[bp], 0.0).astype(np.float64))
            lvl = gt_level[sg[bp]]
            for L in LEVELS:
                diff_add(matched_d[L], grp, lo_k, hi_k, (lvl <= L).astype(np.float64))
            if match_out is not None:
                at0 = lo_k == 0
                pd_match_low[sp[bp[at0]]] = sg[bp[at0]]

        # --- Components with several GTs: Hungarian per distinct active set. ---
        multi_comps = np.unique(pair_comp[~single])
        if len(multi_comps):
            mp, mg, mw, mha, mc = pi[~single], gi[~single], weight[~single], ha_pair[~single], pair_comp[~single]
            order = np.argsort(mc, kind="stable")
            mp, mg, mw, mha, mc = mp[order], mg[order], mw[order], mha[order], mc[order]
            bounds = np.flatnonzero(np.r_[True, mc[1:] != mc[:-1], True])
            for a, b in zip(bounds[:-1], bounds[1:]):
                g = int(gt_group[mg[a]])  # a component lies in one frame, hence one group
                _solve_component(
                    mp[a:b], mg[a:b], mw[a:b], mha[a:b], score, active_until, gt_level,
                    tp_d[g], ghost_d[g], ha_d[g], {L: v[g] for L, v in matched_d.items()},
                    pd_match_low if match_out is not None else None,
                )

    # Predictions active at cutoff j: those passing more than j cutoffs, per group.
    passing = np.zeros((n_groups, n_cut + 1))
    np.add.at(passing, (pd_group, active_until), 1.0)
    active = passing[:, ::-1].cumsum(axis=1)[:, ::-1][:, 1:]
    tp = np.cumsum(tp_d, axis=1)[:, :n_cut]
    ghost = np.cumsum(ghost_d, axis=1)[:, :n_cut]
    sum_ha = np.cumsum(ha_d, axis=1)[:, :n_cut]
    fp = active - tp - ghost
    num_gt = {L: np.bincount(gt_group[gt_level <= L], minlength=n_groups) for L in LEVELS}
    fn = {L: num_gt[L][:, None] - np.cumsum(matched_d[L], axis=1)[:, :n_cut] for L in LEVELS}
    if match_out is not None:
        match_out["pd_match"] = pd_match_low
    counts = ClassCounts(tp=np.rint(tp), fp=np.rint(fp), fn={L: np.rint(v) for L, v in fn.items()},
                         sum_ha=sum_ha, num_gt={L: v.astype(np.int64) for L, v in num_gt.items()})
    return counts.total() if groups is None else counts


def subset_pairs(
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray], pd_keep: np.ndarray, gt_keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs among kept predictions / GTs (boolean masks), re-indexed into the subsets."""
    pi, gi, iou = pairs
    new_p = np.cumsum(pd_keep) - 1
    new_g = np.cumsum(gt_keep) - 1
    ok = pd_keep[pi] & gt_keep[gi]
    return new_p[pi[ok]], new_g[gi[ok]], iou[ok]


def _solve_component(p, g, w, ha, score, active_until, gt_level, tp_d, ghost_d, ha_d, matched_d, match_low):
    """One multi-GT component: Hungarian for each distinct set of active predictions."""
    preds = np.unique(p)
    gts = np.unique(g)
    # Predictions by score, descending; the active set at a cutoff is a prefix.
    preds = preds[np.lexsort((preds, -score[preds].astype(np.float64)))]
    row = {q: i for i, q in enumerate(preds)}
    col = {q: j for j, q in enumerate(gts)}
    W = np.zeros((len(preds), len(gts)), dtype=np.int64)
    H = np.zeros((len(preds), len(gts)), dtype=np.float32)
    E = np.zeros((len(preds), len(gts)), dtype=bool)
    ri = np.fromiter((row[q] for q in p), np.int64, len(p))
    ci = np.fromiter((col[q] for q in g), np.int64, len(g))
    W[ri, ci], H[ri, ci], E[ri, ci] = w, ha, True
    hi_all = active_until[preds]
    for k in range(1, len(preds) + 1):
        hi = hi_all[k - 1]
        lo = hi_all[k] if k < len(preds) else 0
        if hi <= lo:
            continue
        r, c = linear_sum_assignment(W[:k], maximize=True)
        ok = E[r, c]
        r, c = r[ok], c[ok]
        h = H[r, c]
        real = h > 0
        tp_d[lo] += real.sum()
        tp_d[hi] -= real.sum()
        ghost_d[lo] += (~real).sum()
        ghost_d[hi] -= (~real).sum()
        s = float(h[real].astype(np.float64).sum())
        ha_d[lo] += s
        ha_d[hi] -= s
        lv = gt_level[gts[c]]
        for L in matched_d:
            m = float((lv <= L).sum())
            matched_d[L][lo] += m
            matched_d[L][hi] -= m
        if match_low is not None and lo == 0:
            match_low[preds[r]] = gts[c]


def precision_recall(counts: ClassCounts, level: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, heading-weighted precision, recall) per cutoff, float32, as the official code."""
    tp, fp = counts.tp, counts.fp
    fn = counts.fn[level]
    denom = tp + fp
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(denom > 0, (tp / np.where(denom > 0, denom, 1)).astype(np.float32), np.float32(0))
        ph = np.where(
            denom > 0, (counts.sum_ha.astype(np.float32) / np.where(denom > 0, denom, 1)).astype(np.float32), 0
        ).astype(np.float32)
        rden = tp + fn
        r = np.where(rden > 0, (tp / np.where(rden > 0, rden, 1)).astype(np.float32), np.float32(0))
    p = np.where(r == 0, np.float32(1), p).astype(np.float32)
    ph = np.where(r == 0, np.float32(1), ph).astype(np.float32)
    return p, ph, r.astype(np.float32)


def average_precision(precisions: np.ndarray, recalls: np.ndarray, max_recall_delta: float = RECALL_DELTA) -> float:
    """Area under the monotone P/R envelope, extra points every ``max_recall_delta``, in float32.

    A line-by-line port of ``ComputeMeanAveragePrecision`` (metrics_utils.cc): it loops
    over at most ~120 P/R points, so plain Python is fine here.
    """
    f = np.float32
    if len(precisions) == 0:
        return 0.0
    rp: dict[float, np.float32] = {f(0.0): f(1.0)}
    for p, r in zip(np.asarray(precisions, f), np.asarray(recalls, f)):
        rp[r] = max(rp.get(r, f(0.0)), p)
    keys = sorted(rp)
    pr: list[list[np.float32]] = []  # [p, r], recall descending
    last_recall = keys[0]
    max_precision = f(0.0)
    delta = f(max_recall_delta)
    for r in reversed(keys):
        while float(last_recall) - float(r) > float(delta) + 1e-6:
            last_recall = f(last_recall - delta)
            pr.append([max_precision, last_recall])
        max_precision = max(rp[r], max_precision)
        pr.append([max_precision, r])
        last_recall = r
    if len(pr) >= 2:
        pr[-1][0] = pr[-2][0]
    total = f(0.0)
    for i in range(1, len(pr)):
        total = f(total + f(0.5) * f(pr[i - 1][1] - pr[i][1]) * f(pr[i - 1][0] + pr[i][0]))
    return float(total)
