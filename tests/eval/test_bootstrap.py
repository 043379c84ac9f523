"""Per-segment counts and the paired segment bootstrap: a resample's figures are those of a
direct evaluation of the resampled frames; the intervals are seeded and reproducible."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.box_table import write_ground_truth
from conquer.errors import ConquerError
from conquer.eval.bootstrap import Interval, paired_bootstrap, resample_weights
from conquer.eval.evaluate import run_eval
from conquer.eval.segment_counts import FIGURES, figures, read_segment_counts
from conquer.eval.selection import EvalConfig, Selection
from tests.support.stress_frames import ground_truth_table, prediction_table, random_frames

SEGMENTS, PER_SEGMENT = 6, 8


def _tables(seed: int) -> tuple[pa.Table, pa.Table, list[str]]:
    d = random_frames(SEGMENTS * PER_SEGMENT, seed=seed)
    fids = [f"seg{i // PER_SEGMENT:02d}/{1000 + i}" for i in range(SEGMENTS * PER_SEGMENT)]
    return ground_truth_table(d, fids), prediction_table(d, fids), fids


def _resampled(table: pa.Table, weights: np.ndarray) -> pa.Table:
    """The rows of each segment ``weights[s]`` times, each copy a segment of its own."""
    segs = np.array([f.split("/")[0] for f in table.column("frame_id").to_pylist()])
    parts = []
    for s, w in enumerate(weights):
        rows = table.filter(pa.array(segs == f"seg{s:02d}"))
        for k in range(int(w)):
            fid = [f.replace(f"seg{s:02d}/", f"seg{s:02d}copy{k}/") for f in rows.column("frame_id").to_pylist()]
            parts.append(rows.set_column(0, "frame_id", pa.array(fid, pa.string())))
    return pa.concat_tables(parts)


def _resampled_fids(fids: list[str], weights: np.ndarray) -> list[str]:
    return [f.replace(f"seg{s:02d}/", f"seg{s:02d}copy{k}/") for s, w in enumerate(weights) for k in range(int(w))
            for f in fids if f.startswith(f"seg{s:02d}/")]


def _eval(tmp, gt, pred, fids, cfg, name) -> dict:
    write_ground_truth(gt, fids, tmp / f"{name}_gt.parquet")
    pq.write_table(pred, tmp / f"{name}_pred.parquet")
    res = run_eval(tmp / f"{name}_pred.parquet", tmp / name, cfg, ground_truth=tmp / f"{name}_gt.parquet")
    return res.variants


def _direct(metrics: dict) -> dict:
    s = metrics["sparsity"]
    return {
        **{f"{k}/L{L}": metrics[f"LEVEL_{L}"][k] for L in (1, 2) for k in ("mAP", "mAPH")},
        "predictions/scene": s["predictions_per_scene_mean"], "FP/scene": s["false_positives_per_scene"],
        "duplicate FP/scene": s["duplicate_false_positives_per_scene"],
    }


@pytest.mark.parametrize("cfg", [EvalConfig(Selection(score_threshold=0.0, top_n=30)),
                                 EvalConfig(Selection(score_threshold=0.1, nms_classes=("ped", "cyc")))])
def test_resample_figures_equal_a_direct_evaluation(tmp_path, cfg):
    gt, pred, fids = _tables(seed=3)
    full = _eval(tmp_path, gt, pred, fids, cfg, "full")
    weights = resample_weights(SEGMENTS, 4, seed=11)
    assert (weights.sum(1) == SEGMENTS).all() and (weights == 0).any()
    for name, metrics in full.items():
        counts = read_segment_counts(tmp_path / "full" / name)
        assert counts.segments == [f"seg{s:02d}" for s in range(SEGMENTS)]
        assert figures(counts) == pytest.approx(_direct(metrics), abs=1e-7)
    for i, w in enumerate(weights):
        direct = _eval(tmp_path, _resampled(gt, w), _resampled(pred, w), _resampled_fids(fids, w), cfg, f"r{i}")
        for name, metrics in direct.items():
            got = figures(read_segment_counts(tmp_path / "full" / name), w)
            want = _direct(metrics)
            assert set(got) == set(FIGURES)
            assert got == pytest.approx(want, abs=1e-7), (i, name)


def test_segment_counts_file_is_written_and_sums_to_the_totals(tmp_path):
    gt, pred, fids = _tables(seed=4)
    variants = _eval(tmp_path, gt, pred, fids, EvalConfig(Selection(score_threshold=0.0, top_n=30)), "e")
    metrics = variants["top30"]
    c = read_segment_counts(tmp_path / "e" / "top30")
    assert c.frames.tolist() == [PER_SEGMENT] * SEGMENTS
    assert int(c.predictions.sum()) == metrics["sparsity"]["predictions"]
    dup = metrics["sparsity"]["duplicate_false_positives"]
    assert c.duplicate_false_positives.sum(0).tolist() == [dup[k] for k in ("Vehicle", "Pedestrian", "Cyclist")]
    want = [metrics["LEVEL_2"][k]["num_gt"] for k in ("Vehicle", "Pedestrian", "Cyclist")]
    assert c.num_gt[2].sum(0).tolist() == want
    json.loads((tmp_path / "e" / "top30" / "metrics.json").read_text())


def _two_models(tmp_path) -> tuple[list, list]:
    cfg = EvalConfig(Selection(score_threshold=0.0, top_n=30))
    gt, pred, fids = _tables(seed=5)
    _eval(tmp_path, gt, pred, fids, cfg, "a")
    # Model B: the same boxes with jittered scores and a few frames' predictions dropped.
    rng = np.random.default_rng(0)
    score = np.clip(pred.column("score").to_numpy() + rng.normal(0, 0.05, pred.num_rows), 0, 1).astype(np.float32)
    pred_b = pred.set_column(pred.column_names.index("score"), "score", pa.array(score))
    pred_b = pred_b.filter(pa.array(rng.random(pred.num_rows) > 0.2))
    _eval(tmp_path, gt, pred_b, fids, cfg, "b")
    return [read_segment_counts(tmp_path / "a" / "top30")], [read_segment_counts(tmp_path / "b" / "top30")]


def test_bootstrap_is_seeded_and_paired(tmp_path):
    a, b = _two_models(tmp_path)
    r1 = paired_bootstrap(a, b, resamples=200, seed=7)
    r2 = paired_bootstrap(a, b, resamples=200, seed=7)
    r3 = paired_bootstrap(a, b, resamples=200, seed=8)
    assert r1 == r2 and r1 != r3
    fa, fb = figures(a[0]), figures(b[0])
    for k, iv in r1.items():
        assert iv.estimate == pytest.approx(fb[k] - fa[k]) and iv.low <= iv.high and iv.resamples == 200
    # A model against itself: every resample's difference is 0.
    same = paired_bootstrap(a, a, resamples=50, seed=1)
    assert all(iv.low == iv.high == iv.estimate == 0.0 for iv in same.values())
    # A run whose segments come in another order is aligned by name: the same intervals.
    b_rev = read_segment_counts(tmp_path / "b" / "top30")
    perm = np.arange(len(b_rev.segments))[::-1]
    b_rev.segments = [b_rev.segments[i] for i in perm]
    for name in ("frames", "predictions", "false_positives", "duplicate_false_positives", "tp", "fp", "sum_ha"):
        setattr(b_rev, name, getattr(b_rev, name)[perm])
    b_rev.num_gt = {L: v[perm] for L, v in b_rev.num_gt.items()}
    b_rev.fn = {L: v[perm] for L, v in b_rev.fn.items()}
    assert paired_bootstrap(a, [b_rev], resamples=200, seed=7) == r1
    # Seeds: the statistic is the difference of the seed means (two copies of a run = that run).
    assert paired_bootstrap(a + a, b, resamples=50, seed=1) == paired_bootstrap(a, b, resamples=50, seed=1)


def test_bootstrap_refuses_runs_on_other_segments(tmp_path):
    a, b = _two_models(tmp_path)
    other = read_segment_counts(tmp_path / "a" / "top30")
    other.segments = [s + "x" for s in other.segments]
    with pytest.raises(ConquerError, match="different segments"):
        paired_bootstrap(a, [other])
    with pytest.raises(ConquerError, match="unknown figure"):
        paired_bootstrap(a, b, stats=("mAPH/L3",))


def test_verdicts():
    assert Interval(0.02, 0.01, 0.03, 1000).verdict(larger_is_claimed=True) == "holds"
    assert Interval(0.02, 0.01, 0.03, 1000).verdict(larger_is_claimed=False) == "does not hold"
    assert Interval(-0.5, -0.9, -0.1, 1000).verdict(larger_is_claimed=False) == "holds"
    assert Interval(0.01, -0.01, 0.03, 1000).verdict(larger_is_claimed=True) == "undecided"
