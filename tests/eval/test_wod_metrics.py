"""The metric on hand-computed cases, and its fast matching against a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from conquer.eval.average_precision import SCORE_CUTOFFS, average_precision, mean_present, precision_recall
from conquer.eval.wod_metrics import class_counts, effective_level, heading_accuracy
from conquer.ops.iou3d import iou_3d_pairs
from tests.support.stress_frames import random_frames

BOX = np.array([10.0, 5.0, 1.0, 4.0, 2.0, 1.5, 0.3], dtype=np.float32)


def _ap(pd_box, pd_score, pd_frame, gt_box, gt_frame, gt_level, level=2, thr=0.7):
    c = class_counts(np.asarray(pd_box).reshape(-1, 7), np.asarray(pd_score, np.float32), np.asarray(pd_frame),
                     np.asarray(gt_box).reshape(-1, 7), np.asarray(gt_frame), np.asarray(gt_level), thr).counts
    p, ph, r = precision_recall(c, level)
    return average_precision(p, r), average_precision(ph, r), c


def test_perfect_detection():
    ap, aph, c = _ap([BOX], [0.9], [0], [BOX], [0], [1])
    assert ap == pytest.approx(1.0) and aph == pytest.approx(1.0)
    j = np.searchsorted(SCORE_CUTOFFS, np.float32(0.9), side="right")
    assert c.tp[:j].tolist() == [1] * j and c.tp[j:].sum() == 0


def test_one_tp_one_fp_two_gts():
    # TP at 0.9; an FP at 0.8; a second GT never found: P/R = (1, .5) then (.5, .5) -> AP 0.5.
    other = BOX.copy()
    other[0] += 20
    far = BOX.copy()
    far[1] += 30
    ap, _, c = _ap([BOX, far], [0.9, 0.8], [0, 0], [BOX, other], [0, 0], [1, 1])
    assert ap == pytest.approx(0.5, abs=1e-6)
    assert c.fp[0] == 1 and c.fn[2][0] == 1


def test_heading_weighting():
    turned = BOX.copy()
    turned[6] += np.pi / 2  # IoU of a 4 x 2 box turned 90 deg about its centre is 1/3 < 0.7
    ap, aph, _ = _ap([turned], [0.9], [0], [BOX], [0], [1], thr=0.3)
    assert ap == pytest.approx(1.0) and aph == pytest.approx(0.5, abs=1e-6)
    wrapped = 1 - (2 * np.pi - 6.2) / np.pi  # 3.1 and -3.1 are 2 pi - 6.2 apart across +/-pi
    assert heading_accuracy(np.array([3.1]), np.array([-3.1]))[0] == pytest.approx(wrapped, abs=1e-6)


def test_heading_flip_counts_as_tp_with_near_zero_heading_weight():
    flipped = BOX.copy()
    flipped[6] = BOX[6] - np.float32(np.pi)
    assert 0.0 <= heading_accuracy(flipped[6:], BOX[6:])[0] < 1e-6
    ap, aph, c = _ap([flipped], [0.9], [0], [BOX], [0], [1])
    assert c.tp[0] == 1 and c.fp[0] == 0 and ap == pytest.approx(1.0) and aph < 1e-5


def test_zero_heading_accuracy_match_is_neither_tp_nor_fp(monkeypatch):
    """The official code skips a match whose heading accuracy is <= 0: its GT is matched, no TP, no FP."""
    import conquer.eval.wod_metrics as wm

    monkeypatch.setattr(wm, "heading_accuracy", lambda a, b: np.zeros(len(np.atleast_1d(a)), np.float32))
    _, _, c = _ap([BOX], [0.9], [0], [BOX], [0], [1])
    assert c.tp[0] == 0 and c.fp[0] == 0 and c.fn[2][0] == 0


def test_matching_at_the_lowest_cutoff():
    """The matching behind the counts: each prediction's match, best-overlapping GT and IoU, and the pairs."""
    near, far = BOX.copy(), BOX.copy()
    near[0] += 0.2  # IoU about 0.86 with the GT: a duplicate of the better-scored exact copy
    far[0] += 30
    m = class_counts(np.stack([BOX, near, far]), np.float32([0.9, 0.8, 0.7]), np.zeros(3, np.int64), BOX[None],
                     np.zeros(1, np.int64), np.ones(1, np.int64), 0.7)
    assert m.pd_match.tolist() == [0, -1, -1] and m.pd_best_gt.tolist() == [0, 0, -1]
    assert m.pd_iou[0] == pytest.approx(1.0) and 0.7 < m.pd_iou[1] < 1.0 and m.pd_iou[2] == 0
    assert sorted(zip(m.pairs.pd.tolist(), m.pairs.gt.tolist())) == [(0, 0), (1, 0)]
    assert m.counts.tp[0] == 1 and m.counts.fp[0] == 2


def test_levels():
    np.testing.assert_array_equal(effective_level([0, 2, 0, 1, 0], [6, 100, 5, 3, 1000]), [1, 2, 2, 2, 1])
    # A prediction matched to a LEVEL_2 GT is a TP at LEVEL_1 too, and that GT is no FN there.
    ap1, _, c = _ap([BOX], [0.9], [0], [BOX], [0], [2], level=1)
    assert c.num_gt[1] == 0 and c.tp[0] == 1 and c.fn[1][0] == 0
    ap2, _, _ = _ap([BOX], [0.9], [0], [BOX], [0], [2], level=2)
    assert ap2 == pytest.approx(1.0)


def test_no_predictions():
    ap, aph, c = _ap(np.zeros((0, 7)), [], [], [BOX], [0], [1])
    assert ap == 0.0 and c.fn[2][0] == 1


def test_other_frame_does_not_match():
    ap, _, c = _ap([BOX], [0.9], [1], [BOX], [0], [1])
    assert ap == 0.0 and c.fp[0] == 1


def _brute_force(pd_box, score, pd_frame, gt_box, gt_frame, gt_level, thr):
    """The official algorithm literally: one Hungarian per frame and cutoff."""
    n = len(SCORE_CUTOFFS)
    tp, fp, ha = np.zeros(n), np.zeros(n), np.zeros(n)
    fn = {1: np.zeros(n), 2: np.zeros(n)}
    for f in np.unique(np.r_[pd_frame, gt_frame]):
        P = np.flatnonzero(pd_frame == f)
        G = np.flatnonzero(gt_frame == f)
        I = np.zeros((len(P), len(G)), np.float32)
        if len(P) and len(G):
            ii, jj = np.meshgrid(P, G, indexing="ij")
            I = iou_3d_pairs(pd_box[ii.ravel()].astype(np.float64), gt_box[jj.ravel()].astype(np.float64))
            I = I.astype(np.float32).reshape(len(P), len(G))
        W = np.where(I >= np.float32(thr), np.floor(I * np.float32(1e6) + np.float32(0.5)), 0)
        for j, cut in enumerate(SCORE_CUTOFFS):
            act = score[P] >= cut
            matched_gt = np.zeros(len(G), bool)
            n_tp = n_ghost = 0
            if act.any() and len(G):
                r, c = linear_sum_assignment(W[act], maximize=True)
                ok = I[act][r, c] >= np.float32(thr)
                for rr, cc in zip(r[ok], c[ok]):
                    h = heading_accuracy(pd_box[P[act][rr], 6:7], gt_box[G[cc], 6:7])[0]
                    matched_gt[cc] = True
                    if h > 0:
                        n_tp += 1
                        ha[j] += h
                    else:
                        n_ghost += 1
            tp[j] += n_tp
            fp[j] += act.sum() - n_tp - n_ghost
            for L in (1, 2):
                fn[L][j] += ((gt_level[G] <= L) & ~matched_gt).sum()
    return tp, fp, fn, ha


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_matching_equals_brute_force(seed):
    d = random_frames(25, seed=seed, gt_per_frame=14)
    keep = d["gt_num_points"] > 0
    lvl = effective_level(d["gt_difficulty"], d["gt_num_points"])
    for t, thr in ((1, 0.7), (2, 0.5)):
        pm, gm = d["pd_type"] == t, keep & (d["gt_type"] == t)
        args = (d["pd_box"][pm], d["pd_score"][pm], d["pd_frame"][pm], d["gt_box"][gm], d["gt_frame"][gm], lvl[gm])
        c = class_counts(*args, thr).counts
        tp, fp, fn, ha = _brute_force(*args, thr)
        np.testing.assert_array_equal(c.tp, tp)
        np.testing.assert_array_equal(c.fp, fp)
        np.testing.assert_array_equal(c.fn[1], fn[1])
        np.testing.assert_array_equal(c.fn[2], fn[2])
        np.testing.assert_allclose(c.sum_ha, ha, atol=1e-4)


def test_ap_envelope_and_interpolation():
    # P/R points (1.0, 0.2), (0.5, 0.6), (0.8, 0.4): envelope 1 on [0, .2], .8 on (.2, .4], .5 on (.4, .6].
    ap = average_precision(np.array([1.0, 0.5, 0.8]), np.array([0.2, 0.6, 0.4]))
    assert ap == pytest.approx(0.2 * 1.0 + 0.05 * 0.9 + 0.15 * 0.8 + 0.05 * 0.65 + 0.15 * 0.5, abs=1e-6)


@pytest.mark.parametrize("n", [1, 18])
def test_perfect_score_is_exactly_one(n):
    # Precision 1 up to recall 1 in n steps: the float32 sum of the trapezoids rounds to
    # 1.0000001 (n=1) or 1.0000002 (n=18) before the clip.
    recall = (np.arange(1, n + 1) / n).astype(np.float32)
    assert average_precision(np.ones(n, np.float32), recall) == 1.0
    # And through the counts: n GTs found one per cutoff, no false positive.
    boxes = np.tile(BOX, (n, 1))
    boxes[:, 0] += 10 * np.arange(n)
    ap, aph, _ = _ap(boxes, np.linspace(0.9, 0.2, n), np.zeros(n, int), boxes, np.zeros(n, int), np.ones(n, int))
    assert ap == 1.0 and aph == 1.0
    assert mean_present([ap, aph, None]) == 1.0


@pytest.mark.parametrize("pd_sorted", [True, False])
def test_edges_by_component_then_score_is_the_lexsort(pd_sorted):
    from conquer.eval.wod_metrics import _by_component_then_score

    rng = np.random.default_rng(11)
    n = 5000
    comp = rng.integers(0, 300, n)
    values = np.r_[np.float32(-0.0), rng.random(40).astype(np.float32), 1.0, -rng.random(5), -3.0, 7.0]
    score = rng.choice(values, n).astype(np.float32)
    pd = np.sort(rng.integers(0, 2000, n)) if pd_sorted else rng.integers(0, 2000, n)
    expected = np.lexsort((pd, -score.astype(np.float64), comp))
    np.testing.assert_array_equal(_by_component_then_score(comp, score, pd), expected)
    score[::97] = np.nan  # direct callers only: the inputs refuse NaN scores
    expected = np.lexsort((pd, -score.astype(np.float64), comp))
    np.testing.assert_array_equal(_by_component_then_score(comp, score, pd), expected)


def test_cutoffs_passed_is_the_binary_search():
    """Every float32 within 300 ulps of each standard cutoff, random scores in [-1, 2] and the edges."""
    from conquer.eval.average_precision import cutoffs_passed

    steps = np.arange(-300, 301, dtype=np.int64)
    near = (SCORE_CUTOFFS.view(np.int32).astype(np.int64)[:, None] + steps[None, :]).ravel()
    near = near[(near >= 0) & (near < 2**31)].astype(np.int32).view(np.float32)
    rng = np.random.default_rng(12)
    score = np.r_[near, -near, rng.uniform(-1, 2, 100_000).astype(np.float32),
                  np.array([0.0, -0.0, 1.0, np.nextafter(1, 0), 1e30, -1e30], np.float32)].astype(np.float32)
    expected = np.searchsorted(SCORE_CUTOFFS, score, side="right")
    np.testing.assert_array_equal(cutoffs_passed(score), expected)
    with_nan = np.r_[score[:50], np.float32(np.nan)]
    np.testing.assert_array_equal(cutoffs_passed(with_nan), np.searchsorted(SCORE_CUTOFFS, with_nan, side="right"))
    other = np.array([0.1, 0.5, 0.9], np.float32)
    np.testing.assert_array_equal(cutoffs_passed(score, other), np.searchsorted(other, score, side="right"))


def test_the_matching_without_compiled_kernels_gives_the_same_counts(monkeypatch):
    """Where no C compiler built the kernels, the numpy candidate search and the scipy crowds give the
    same counts and matches, bit for bit (a low IoU threshold: crowds are rare in random frames)."""
    import conquer.eval.crowd_matching as crowds
    import conquer.eval.wod_metrics as wm
    import conquer.ops.iou3d as iou3d

    d = random_frames(400, seed=8, gt_per_frame=20, pred_per_gt=2.5)
    keep = d["gt_num_points"] > 0
    lvl = effective_level(d["gt_difficulty"], d["gt_num_points"])
    pm, gm = d["pd_type"] == 1, keep & (d["gt_type"] == 1)
    args = (d["pd_box"][pm], d["pd_score"][pm], d["pd_frame"][pm], d["gt_box"][gm], d["gt_frame"][gm], lvl[gm], 0.1)
    seen = []
    monkeypatch.setattr(wm, "crowd_matches", lambda c: seen.append(len(c.row_off) - 1) or crowds.crowd_matches(c))
    compiled = class_counts(*args)
    monkeypatch.setattr(iou3d, "_KERNEL", None)
    monkeypatch.setattr(crowds, "_KERNEL", None)
    plain = class_counts(*args)
    assert seen[0] == seen[1] >= 10  # crowds solved on both paths
    for name in ("tp", "fp", "sum_ha"):
        np.testing.assert_array_equal(getattr(compiled.counts, name), getattr(plain.counts, name))
    np.testing.assert_array_equal(compiled.pd_match, plain.pd_match)
    assert (compiled.pd_match >= 0).sum() > 100


def test_a_negative_score_is_active_at_no_cutoff_and_wins_no_match():
    """A parquet score may be negative (scores are only checked finite there): such a prediction passes no
    cutoff, so the GT goes to the other prediction even though the negative one overlaps it exactly."""
    gt = np.array([[0, 0, 0, 4, 2, 1.5, 0]], np.float32)
    pd = np.array([[0, 0, 0, 4, 2, 1.5, np.pi], [0.5, 0, 0, 4, 2, 1.5, 0]], np.float32)
    m = class_counts(pd, np.array([-0.5, 0.5], np.float32), np.zeros(2, np.int64), gt, np.zeros(1, np.int64),
                     np.ones(1, np.int64), 0.5)
    assert m.pd_match.tolist() == [-1, 0]
    assert m.counts.tp[0] == 1 and m.counts.sum_ha[0] > 0.99


@pytest.mark.parametrize("code", [1, 2])
def test_subset_counts_equal_each_groups_own_matching_bit_for_bit(code):
    """Counts of the pairs within groups, from the full matching (its components within one group reused,
    the others solved again), equal matching each group's boxes alone, with groups drawn at random so that
    many components, crowds among them, have a pair across groups (a low IoU threshold: crowds are rare in
    random frames)."""
    from conquer.eval.wod_metrics import subset_counts

    d = random_frames(300, seed=21, gt_per_frame=20, pred_per_gt=2.5)
    pm, gm = d["pd_type"] == code, (d["gt_type"] == code) & (d["gt_num_points"] > 0)
    pb, ps, pf = d["pd_box"][pm], d["pd_score"][pm], d["pd_frame"][pm]
    gb, gf = d["gt_box"][gm], d["gt_frame"][gm]
    gl = effective_level(d["gt_difficulty"][gm], d["gt_num_points"][gm])
    rng = np.random.default_rng(4)
    pd_group, gt_group = rng.integers(0, 3, len(pb)), rng.integers(0, 3, len(gb))
    # Most boxes share their frame-mates' group, as distance shards do; the rest cross.
    same_p, same_g = rng.random(len(pb)) < 0.8, rng.random(len(gb)) < 0.8
    pd_group[same_p], gt_group[same_g] = pf[same_p] % 3, gf[same_g] % 3
    full = class_counts(pb, ps, pf, gb, gf, gl, 0.1)
    got = subset_counts(full, ps, pd_group, gt_group, 3, gl)
    e, comp = full.solved.edges, full.solved.edge_comp
    across = np.unique(comp[pd_group[e.pd] != gt_group[e.gt]])
    assert len(across) > 20 and len(np.unique(comp)) - len(across) > 100
    assert np.isin(full.solved.gt_comp[full.solved.multi.gt], across).any()  # a crowd solved again
    for s in range(3):
        p, g = pd_group == s, gt_group == s
        alone = class_counts(pb[p], ps[p], pf[p], gb[g], gf[g], gl[g], 0.1).counts
        mine = got.group(s)
        for f in ("tp", "fp", "sum_ha"):
            np.testing.assert_array_equal(getattr(mine, f), getattr(alone, f), err_msg=f)
        for L in (1, 2):
            np.testing.assert_array_equal(mine.fn[L], alone.fn[L])
            assert int(mine.num_gt[L]) == int(alone.num_gt[L])
