"""The matching's counts over the score cutoffs: each match is held for a range of cutoffs (from the
lowest to the first its prediction fails), so the counts are difference arrays over the cutoffs,
summed by ``bincount`` and read out by a cumulative sum."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.eval.average_precision import LEVELS, ClassCounts


@dataclass
class MatchRanges:
    """Matches [M], each held for the cutoffs [lo, hi): its GT and heading accuracy, by component."""

    gt: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ha: np.ndarray

    def take(self, index: np.ndarray) -> MatchRanges:
        return MatchRanges(self.gt[index], self.lo[index], self.hi[index], self.ha[index])

    @classmethod
    def merged(cls, parts: list[tuple[MatchRanges, np.ndarray]]) -> MatchRanges:
        """Ranges of disjoint component sets, each [(ranges, their components' labels)], by component
        label: one stable sort, so each component's ranges keep their order."""
        comp = np.concatenate([c for _, c in parts])
        order = np.argsort(comp, kind="stable")
        return cls(*(np.concatenate([getattr(r, f) for r, _ in parts])[order] for f in ("gt", "lo", "hi", "ha")))


def _diff_add(target: np.ndarray, group: np.ndarray, start: np.ndarray, stop: np.ndarray, value: np.ndarray) -> None:
    """target[group, start:stop] += value for many ranges (a difference array [G, n_cut + 1]); by
    ``bincount`` over the flat index, ~10x faster than ``np.add.at``."""
    width = target.shape[-1]
    value = np.asarray(value, np.float64)
    flat = target.reshape(-1)
    flat += np.bincount(group * width + start, weights=value, minlength=flat.size)
    flat -= np.bincount(group * width + stop, weights=value, minlength=flat.size)


@dataclass
class CutoffTally:
    """The matches' counts as difference arrays over the cutoffs ([G, n_cut + 1], or one
    group's rows [n_cut + 1]): their cumulative sums are the counts at each cutoff."""

    tp: np.ndarray
    ghost: np.ndarray  # matches with heading accuracy 0: their GT is matched, yet no TP and no FP
    ha: np.ndarray  # heading-accuracy sums of the TPs
    matched: dict[int, np.ndarray]  # matched GTs of each evaluated level

    @classmethod
    def zeros(cls, n_groups: int, n_cut: int) -> CutoffTally:
        shape = (n_groups, n_cut + 1)
        return cls(np.zeros(shape), np.zeros(shape), np.zeros(shape), {lvl: np.zeros(shape) for lvl in LEVELS})

    def add_ranges(self, group: np.ndarray, start: np.ndarray, stop: np.ndarray, ha: np.ndarray,
                   level: np.ndarray) -> None:
        """Matches [M] of ``group``, each held for the cutoffs [start, stop), with their
        heading accuracy and their GT's effective level."""
        real_tp = ha > 0
        _diff_add(self.tp, group, start, stop, real_tp.astype(np.float64))
        _diff_add(self.ghost, group, start, stop, (~real_tp).astype(np.float64))
        _diff_add(self.ha, group, start, stop, np.where(real_tp, ha, 0.0).astype(np.float64))
        for L in LEVELS:
            _diff_add(self.matched[L], group, start, stop, (level <= L).astype(np.float64))

    def add(self, ranges: MatchRanges, gt_group: np.ndarray, gt_level: np.ndarray) -> None:
        """Match ranges, each counted in its GT's group."""
        self.add_ranges(gt_group[ranges.gt], ranges.lo, ranges.hi, ranges.ha, gt_level[ranges.gt])

    def counts(self, pd_group: np.ndarray, active_until: np.ndarray, gt_group: np.ndarray,
               gt_level: np.ndarray) -> ClassCounts:
        """The per-group counts at every cutoff, given each prediction's group and number of cutoffs passed."""
        n_groups, n_cut = self.tp.shape[0], self.tp.shape[1] - 1
        # Predictions active at cutoff j: those passing more than j cutoffs, per group.
        passing = np.zeros((n_groups, n_cut + 1))
        np.add.at(passing, (pd_group, active_until), 1.0)
        active = passing[:, ::-1].cumsum(axis=1)[:, ::-1][:, 1:]
        tp = np.cumsum(self.tp, axis=1)[:, :n_cut]
        ghost = np.cumsum(self.ghost, axis=1)[:, :n_cut]
        sum_ha = np.cumsum(self.ha, axis=1)[:, :n_cut]
        fp = active - tp - ghost
        num_gt = {L: np.bincount(gt_group[gt_level <= L], minlength=n_groups) for L in LEVELS}
        fn = {L: num_gt[L][:, None] - np.cumsum(self.matched[L], axis=1)[:, :n_cut] for L in LEVELS}
        return ClassCounts(tp=np.rint(tp), fp=np.rint(fp), fn={L: np.rint(v) for L, v in fn.items()},
                           sum_ha=sum_ha, num_gt={L: v.astype(np.int64) for L, v in num_gt.items()})
