"""A class's per-cutoff counts, and their precision / recall and average precision, as the official metric.

See :mod:`conquer.eval.wod_metrics` for the semantics (P, P_H, R per score cutoff; AP the
area under the monotone precision envelope, with extra points every 0.05 recall).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

RECALL_DELTA = 0.05
#: The standard WOD score cutoffs: 0.00 .. 0.99 and 1.0, as float32.
SCORE_CUTOFFS = np.array([x * 0.01 for x in range(100)] + [1.0], dtype=np.float32)
LEVELS = (1, 2)


def cutoffs_passed(score: np.ndarray, cutoffs: np.ndarray = SCORE_CUTOFFS) -> np.ndarray:
    """How many of the sorted ``cutoffs`` each float32 score reaches (``score >= cutoff``) [N] int64:
    ``np.searchsorted(cutoffs, score, side="right")``. For the standard cutoffs (about k / 100) a guess
    from the score and one correction each way gives the same counts ~3x faster than the binary search
    (the scores of 1.2M predictions are counted twice an eval)."""
    score = np.asarray(score, np.float32)
    if cutoffs is not SCORE_CUTOFFS or np.isnan(score).any():  # NaN sorts last in the binary search
        return np.searchsorted(cutoffs, score, side="right").astype(np.int64)
    top = len(SCORE_CUTOFFS) - 1
    k = np.clip(np.floor(score.astype(np.float64) * 100), 0, top).astype(np.int64)  # within one of the answer
    k += (k < top) & (score >= SCORE_CUTOFFS[np.minimum(k + 1, top)])
    k -= score < SCORE_CUTOFFS[k]
    return k + 1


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

    def group(self, g: int) -> "ClassCounts":
        """The counts of group ``g`` (of counts counted by group)."""
        return ClassCounts(tp=self.tp[g], fp=self.fp[g], fn={L: v[g] for L, v in self.fn.items()},
                           sum_ha=self.sum_ha[g], num_gt={L: int(v[g]) for L, v in self.num_gt.items()})

    def total(self) -> "ClassCounts":
        """The counts summed over groups (itself when not grouped)."""
        if self.tp.ndim == 1:
            return self
        return ClassCounts(tp=self.tp.sum(0), fp=self.fp.sum(0), fn={L: v.sum(0) for L, v in self.fn.items()},
                           sum_ha=self.sum_ha.sum(0), num_gt={L: int(v.sum()) for L, v in self.num_gt.items()})


def mean_present(values: Iterable[float | None]) -> float | None:
    """The mean of the values that are not None (None if none is): mAP over the classes
    with GTs, a class without GTs at a level being left out."""
    present = [v for v in values if v is not None]
    return unit_clip(float(np.mean(present))) if present else None


def unit_clip(value: float) -> float:
    """``value`` clipped to [0, 1]: float32 sums of areas that add up to exactly 1 can round
    to 1.0000001, which no AP can be."""
    return min(max(value, 0.0), 1.0)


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
    # The float32 sum of the trapezoids can round past 1 (a perfect score gives 1.0000001).
    return unit_clip(float(total))
