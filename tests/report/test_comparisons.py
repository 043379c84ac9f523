"""The model comparisons table: two frameworks' Objects exports, evaluated on one ground truth, compared
with paired bootstrap intervals; the paper's own pair is left to the claims table."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conquer.box_table import write_ground_truth
from conquer.eval.evaluate import run_eval
from conquer.eval.export import export_wod_bin
from conquer.eval.selection import EvalConfig, Selection
from conquer.report.collect import collect
from conquer.report.comparisons import comparisons_table
from conquer.report.report import make_report
from tests.report.test_claims import _gt_and_pred, _with_duplicates, evals  # noqa: F401 (a fixture)

CFG = EvalConfig(Selection(score_threshold=0.1))


def _framework(tmp: Path, label: str, pred) -> Path:
    pq.write_table(pred, tmp / f"{label}.parquet")
    export_wod_bin(tmp / f"{label}.parquet", tmp / f"{label}.bin")
    out = tmp / "eval" / label
    run_eval(tmp / f"{label}.bin", out, CFG, ground_truth=tmp / "gt.parquet", meta={"label": label})
    return out


@pytest.fixture
def frameworks(tmp_path):
    gt, pred, fids = _gt_and_pred(seed=2)
    write_ground_truth(gt, fids, tmp_path / "gt.parquet")
    _framework(tmp_path, "FrameworkA", pred)
    _framework(tmp_path, "FrameworkB", _with_duplicates(pred, 0.7, 3))  # the same boxes plus duplicates
    return tmp_path


def test_two_frameworks_get_intervals_and_readings(frameworks):
    table = comparisons_table(collect([frameworks / "eval"]), resamples=200)
    rows = {r[4]: r for r in table.rows}
    assert set(rows) == {"mAPH/L2", "mAP/L2", "predictions/scene", "duplicate FP/scene"}
    for r in rows.values():
        assert r[1] == "FrameworkA" and r[2] == "FrameworkB" and r[10] == "8"
    # B holds A's detections plus duplicates: more predictions and duplicates per scene, both shown.
    assert rows["duplicate FP/scene"][9] == "B higher" and rows["predictions/scene"][9] == "B higher"
    low, high = (float(x) for x in rows["duplicate FP/scene"][8].strip("[]").split(","))
    assert 0 < low <= float(rows["duplicate FP/scene"][7]) <= high
    report = make_report([frameworks / "eval"], frameworks / "report", paper=False, picture=False, resamples=200)
    text = (report.out / "tables.md").read_text()
    assert "## Model comparisons" in text and "FrameworkB" in text


def test_a_single_model_or_the_papers_pair_alone_gets_no_comparison(frameworks, evals):  # noqa: F811
    one = collect([frameworks / "eval" / "FrameworkA"])
    assert comparisons_table(one, resamples=50) is None
    assert comparisons_table(collect([evals / "evals"]), resamples=50) is None  # Voxel-DETR vs ConQueR: the claims
