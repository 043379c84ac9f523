"""The matching of crowds: components of the "IoU >= threshold" graph with several GTs.

A crowd is matched once per distinct set of active predictions, a prefix of its predictions sorted by
score: the maximum-weight assignment of the prefix to the crowd's GTs (the official matcher's
Hungarian, weights ``round(IoU * 1e6)``), held for the cutoffs at which that prefix is the active set.
Where the compiled kernel (``_crowd_kernel.c``) is built, every crowd is solved in one call; without it
each solve is a ``scipy.optimize.linear_sum_assignment`` call. Both give the same matches in the same
order (the tests compare them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The version of ``_crowd_kernel.c`` this module calls; a build of another version is not used.
KERNEL_VERSION = 1
try:
    import conquer.eval._crowd_kernel as _KERNEL
except ImportError:  # not built (no C compiler at install): one scipy call a solve
    _KERNEL = None
if getattr(_KERNEL, "VERSION", None) != KERNEL_VERSION:
    _KERNEL = None


@dataclass
class Crowds:
    """Crowds as flat arrays: crowd ``c`` has rows ``row_off[c]:row_off[c + 1]`` (its predictions by score,
    descending, and the cutoffs each passes), columns (its GTs, ascending) and edges (crowd-local row and
    column, weight, heading accuracy)."""

    row_off: np.ndarray  # [C + 1] int64
    col_off: np.ndarray  # [C + 1]
    edge_off: np.ndarray  # [C + 1]
    row_pd: np.ndarray  # [R] prediction index
    row_hi: np.ndarray  # [R] cutoffs passed (active_until), non-increasing within a crowd
    col_gt: np.ndarray  # [G] GT index
    edge_row: np.ndarray  # [E]
    edge_col: np.ndarray  # [E]
    edge_weight: np.ndarray  # [E] int64
    edge_ha: np.ndarray  # [E] float32

    @classmethod
    def of_edges(cls, pd: np.ndarray, gt: np.ndarray, weight: np.ndarray, ha: np.ndarray, comp: np.ndarray,
                 score: np.ndarray, active_until: np.ndarray) -> Crowds:
        """From the crowds' edges [E] (prediction, GT, weight, heading accuracy, component label)."""
        i64 = np.int64
        if not len(pd):
            zero, none = np.zeros(1, i64), np.zeros(0, i64)
            return cls(zero, zero, zero, none, none, none, none, none, none, np.zeros(0, np.float32))
        # Edges by crowd, then by row (score descending, then index): a row's number is a running count of
        # new (crowd, prediction) pairs.
        order = np.lexsort((pd, -score[pd].astype(np.float64), comp))
        pd, gt, weight, ha, comp = pd[order], gt[order], weight[order], ha[order], comp[order]
        new_crowd = np.r_[True, comp[1:] != comp[:-1]]
        new_row = new_crowd | np.r_[True, pd[1:] != pd[:-1]]
        crowd, row = np.cumsum(new_crowd) - 1, np.cumsum(new_row) - 1
        row_off = np.r_[row[new_crowd], row[-1] + 1]
        # Columns: the (crowd, GT) pairs sorted, numbered the same way.
        by_gt = np.lexsort((gt, crowd))
        g_sorted, c_sorted = gt[by_gt], crowd[by_gt]
        new_col = np.r_[True, (g_sorted[1:] != g_sorted[:-1]) | (c_sorted[1:] != c_sorted[:-1])]
        col_sorted = np.cumsum(new_col) - 1
        col = np.empty_like(col_sorted)
        col[by_gt] = col_sorted
        col_off = np.r_[col_sorted[np.r_[True, c_sorted[1:] != c_sorted[:-1]]], col_sorted[-1] + 1]
        row_pd = pd[new_row]
        return cls(row_off.astype(i64), col_off.astype(i64), np.r_[np.flatnonzero(new_crowd), len(pd)].astype(i64),
                   row_pd.astype(i64), active_until[row_pd].astype(i64), g_sorted[new_col].astype(i64),
                   (row - row_off[crowd]).astype(i64), (col - col_off[crowd]).astype(i64), weight.astype(i64),
                   ha.astype(np.float32))

    def capacity(self) -> int:
        """An upper bound of the matches: each of a crowd's prefixes matches at most min(k, columns)."""
        rows, cols = np.diff(self.row_off), np.diff(self.col_off)
        return int((rows * np.minimum(rows, cols)).sum())


@dataclass
class CrowdMatches:
    """Each match [M] of a crowd's prefix: prediction, GT, the cutoffs [lo, hi) it is held for, and its
    heading accuracy; by crowd, prefix and row."""

    pd: np.ndarray
    gt: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ha: np.ndarray


def crowd_matches(crowds: Crowds, compiled: bool | None = None) -> CrowdMatches:
    """The matches of every crowd at each of its active sets (``compiled``: the kernel or the scipy path;
    default the kernel where built)."""
    if compiled is None:
        compiled = _KERNEL is not None
    if compiled:
        if _KERNEL is None:
            raise RuntimeError("the compiled crowd kernel is not built")
        cap = crowds.capacity()
        out = CrowdMatches(*(np.empty(cap, np.int64) for _ in range(4)), np.empty(cap, np.float32))
        c = crowds
        n = _KERNEL.crowd_matches(c.row_off, c.col_off, c.edge_off, c.row_pd, c.row_hi, c.col_gt, c.edge_row,
                                  c.edge_col, c.edge_weight, c.edge_ha, out.pd, out.gt, out.lo, out.hi, out.ha)
        return CrowdMatches(out.pd[:n], out.gt[:n], out.lo[:n], out.hi[:n], out.ha[:n])
    parts = [_one_crowd(crowds, k) for k in range(len(crowds.row_off) - 1)]
    if not parts:
        return CrowdMatches(*(np.zeros(0, np.int64) for _ in range(4)), np.zeros(0, np.float32))
    return CrowdMatches(*(np.concatenate(col) for col in zip(*parts)))


def _one_crowd(c: Crowds, k_crowd: int) -> tuple[np.ndarray, ...]:
    """One crowd's matches with one scipy call a prefix (the kernel's loop, in Python)."""
    from scipy.optimize import linear_sum_assignment  # ~0.2 s to import: only without the kernel

    r0, r1 = c.row_off[k_crowd], c.row_off[k_crowd + 1]
    c0, c1 = c.col_off[k_crowd], c.col_off[k_crowd + 1]
    e = slice(c.edge_off[k_crowd], c.edge_off[k_crowd + 1])
    nr, nc = r1 - r0, c1 - c0
    weight, ha, edge = np.zeros((nr, nc), np.int64), np.zeros((nr, nc), np.float32), np.zeros((nr, nc), bool)
    weight[c.edge_row[e], c.edge_col[e]] = c.edge_weight[e]
    ha[c.edge_row[e], c.edge_col[e]] = c.edge_ha[e]
    edge[c.edge_row[e], c.edge_col[e]] = True
    hi_all = c.row_hi[r0:r1]
    out: list[tuple] = []
    for k in range(1, nr + 1):
        hi = hi_all[k - 1]
        lo = hi_all[k] if k < nr else 0
        if hi <= lo:
            continue
        r, col = linear_sum_assignment(weight[:k], maximize=True)
        ok = edge[r, col]
        r, col = r[ok], col[ok]
        out.append((c.row_pd[r0 + r], c.col_gt[c0 + col], np.full(len(r), lo), np.full(len(r), hi), ha[r, col]))
    if not out:
        return tuple(np.zeros(0, np.int64) for _ in range(4)) + (np.zeros(0, np.float32),)
    return tuple(np.concatenate(x).astype(t) for x, t in zip(zip(*out), (np.int64,) * 4 + (np.float32,)))
