"""The crowds' matching: the compiled kernel against the scipy path and against brute force; the
components' labels against scipy's."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import conquer.eval.crowd_matching as cm
from conquer.eval.crowd_matching import Crowds, crowd_matches
from conquer.eval.wod_metrics import connected_labels


def _random_crowds(n_crowds: int, seed: int, max_side: int = 6, ties: bool = False) -> Crowds:
    """Crowds of 1-6 predictions and 2-6 GTs with random edges (each crowd connected or not: the matching
    does not care), scores with repeats, weights with ties when ``ties``."""
    rng = np.random.default_rng(seed)
    pd, gt, comp = [], [], []
    p0 = g0 = 0
    for c in range(n_crowds):
        nr, nc = rng.integers(1, max_side + 1), rng.integers(2, max_side + 1)
        mask = rng.random((nr, nc)) < 0.6
        mask[:, 0] |= ~mask.any(axis=1)  # every prediction has an edge
        mask[0, :] |= ~mask.any(axis=0)  # and every GT
        r, k = np.nonzero(mask)
        pd.append(p0 + r)
        gt.append(g0 + k)
        comp.append(np.full(len(r), c * 7 + 3))  # labels need only be ordered
        p0, g0 = p0 + nr, g0 + nc
    pd, gt, comp = np.concatenate(pd), np.concatenate(gt), np.concatenate(comp)
    weight = rng.integers(500_000, 500_004 if ties else 1_000_001, len(pd))
    ha = rng.random(len(pd)).astype(np.float32)
    score = rng.choice(np.linspace(0.05, 0.95, 7), p0).astype(np.float32)
    active_until = np.searchsorted(np.linspace(0, 1, 101), score, side="right")
    return Crowds.of_edges(pd, gt, weight, ha, comp, score, active_until)


def _matrix(c: Crowds, k: int) -> tuple[np.ndarray, np.ndarray]:
    nr, nc = np.diff(c.row_off)[k], np.diff(c.col_off)[k]
    e = slice(c.edge_off[k], c.edge_off[k + 1])
    w, edge = np.zeros((nr, nc), np.int64), np.zeros((nr, nc), bool)
    w[c.edge_row[e], c.edge_col[e]] = c.edge_weight[e]
    edge[c.edge_row[e], c.edge_col[e]] = True
    return w, edge


@pytest.mark.parametrize("ties", [False, True])
def test_the_compiled_crowds_give_the_scipy_paths_matches(ties):
    assert cm._KERNEL is not None, "the compiled crowd kernel is not built"
    crowds = _random_crowds(300, seed=4, ties=ties)
    a, b = crowd_matches(crowds, compiled=True), crowd_matches(crowds, compiled=False)
    assert len(a.pd) > 500
    for x, y in zip((a.pd, a.gt, a.lo, a.hi, a.ha), (b.pd, b.gt, b.lo, b.hi, b.ha)):
        np.testing.assert_array_equal(x, y)
        assert x.dtype == y.dtype


@pytest.mark.parametrize("compiled", [True, False])
def test_each_active_set_gets_a_maximum_weight_matching(compiled):
    """Brute force over every assignment of each prefix: the matches' weight is the maximum, each
    prediction and GT is matched at most once, and only along edges."""
    crowds = _random_crowds(60, seed=5, max_side=4)
    m = crowd_matches(crowds, compiled=compiled)
    for k in range(len(crowds.row_off) - 1):
        w, edge = _matrix(crowds, k)
        rows = crowds.row_pd[crowds.row_off[k]:crowds.row_off[k + 1]]
        cols = crowds.col_gt[crowds.col_off[k]:crowds.col_off[k + 1]]
        hi_all = crowds.row_hi[crowds.row_off[k]:crowds.row_off[k + 1]]
        for n in range(1, len(rows) + 1):
            lo = hi_all[n] if n < len(rows) else 0
            if hi_all[n - 1] <= lo:
                continue
            mine = np.isin(m.pd, rows[:n]) & (m.lo == lo) & (m.hi == hi_all[n - 1])
            r = [list(rows).index(p) for p in m.pd[mine]]
            c = [list(cols).index(g) for g in m.gt[mine]]
            assert len(set(r)) == len(r) and len(set(c)) == len(c) and edge[r, c].all()
            best = max(sum(w[i, j] for i, j in zip(perm_r, perm_c))
                       for size in range(min(n, w.shape[1]) + 1)
                       for perm_r in itertools.combinations(range(n), size)
                       for perm_c in itertools.permutations(range(w.shape[1]), size))
            assert w[r, c].sum() == best


def test_no_crowds_no_matches():
    empty = Crowds.of_edges(*(np.zeros(0, np.int64) for _ in range(3)), np.zeros(0, np.float32),
                            np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int64))
    for compiled in (True, False):
        assert len(crowd_matches(empty, compiled=compiled).pd) == 0


def test_the_kernel_refuses_inconsistent_offsets():
    crowds = _random_crowds(5, seed=6)
    crowds.row_off[-1] += 1
    with pytest.raises(ValueError, match="inconsistent"):
        crowd_matches(crowds, compiled=True)


@pytest.mark.parametrize("seed", [0, 1])
def test_connected_labels_partition_as_scipy(seed):
    rng = np.random.default_rng(seed)
    n = 3000
    u, v = rng.integers(0, n, 2500), rng.integers(0, n, 2500)
    chain = np.arange(400, 900)  # a long chain: many hooking rounds for plain propagation
    u, v = np.r_[u, chain], np.r_[v, chain + 1]
    mine = connected_labels(u, v, n)
    _, ref = connected_components(coo_matrix((np.ones(len(u)), (u, v)), shape=(n, n)), directed=False)
    # The same partition, labelled by each component's smallest node (so ordered as scipy's labels).
    assert len(np.unique(mine)) == ref.max() + 1
    np.testing.assert_array_equal(np.unique(np.c_[mine, ref], axis=0)[:, 1], np.arange(ref.max() + 1))
    assert np.all(mine <= np.arange(n)) and np.all(mine[mine] == mine)


def test_a_tall_crowd_needs_no_square_buffers():
    """One crowd of 3,000 predictions on 2 GTs: the kernel's buffers are sized by its 6,000 cells (a square
    of its longest side would be 72 MB), and it matches the scipy path."""
    rng = np.random.default_rng(9)
    n = 3000
    pd = np.repeat(np.arange(n), 2)
    gt = np.tile([0, 1], n)
    score = rng.random(n).astype(np.float32)
    crowds = Crowds.of_edges(pd, gt, rng.integers(500_000, 1_000_000, 2 * n), rng.random(2 * n).astype(np.float32),
                             np.zeros(2 * n, np.int64), score,
                             np.searchsorted(np.linspace(0, 1, 101).astype(np.float32), score, side="right"))
    a, b = crowd_matches(crowds, compiled=True), crowd_matches(crowds, compiled=False)
    for x, y in zip((a.pd, a.gt, a.lo, a.hi, a.ha), (b.pd, b.gt, b.lo, b.hi, b.ha)):
        np.testing.assert_array_equal(x, y)
