"""What eval says about its inputs: ground-truth boxes excluded for zero points, a threshold
that selects nothing, and the checkpoint a `conquer predict` file records."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.errors import DataError
from conquer.eval.evaluate import run_eval
from conquer.eval.selection import EvalConfig, Selection
from conquer_cli.app import main
from tests.support.stress_frames import write_eval_files

FIDS = [f"seg{i // 10:02d}/{1000 + i}" for i in range(30)]
ORIGIN = {"checkpoint": "runs/a/checkpoints/best.pt", "checkpoint_step": 1200, "config_sha256": "0123456789abcdef"}


@pytest.fixture
def files(tmp_path):
    pred, gt = write_eval_files(tmp_path, FIDS, seed=7)
    return tmp_path, pred, gt


def _cli(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    return capsys.readouterr().out


def test_ground_truth_counts_and_the_printed_line(files, capsys):
    tmp, _, gt = files
    zero = np.asarray(gt.column("num_points")) == 0
    label = np.asarray(gt.column("label"))
    assert zero.any()  # the stress set has boxes without points
    out = _cli(["eval", "--predictions", str(tmp / "pred.parquet"), "--ground-truth", str(tmp / "gt.parquet"),
                "--out", str(tmp / "ev")], capsys)
    counts = json.loads((tmp / "ev" / "score0.1" / "metrics.json").read_text())["meta"]["ground_truth_boxes"]
    assert counts["boxes"] == len(label) and counts["excluded_zero_points"] == int(zero.sum())
    for name, code in (("Vehicle", 1), ("Pedestrian", 2), ("Cyclist", 4)):
        assert counts["by_class"][name] == {"boxes": int((label == code).sum()),
                                            "excluded_zero_points": int((zero & (label == code)).sum())}
    line = next(x for x in out.splitlines() if x.startswith("ground truth:"))
    assert f"{len(label):,} boxes, {int(zero.sum())} with zero points excluded" in line
    assert "nothing selected" not in out


def test_every_score_below_the_threshold_is_a_note(files, capsys):
    tmp, pred, _ = files
    low = pa.array(np.linspace(0.01, 0.07, pred.num_rows).astype(np.float32))
    pq.write_table(pred.set_column(pred.column_names.index("score"), "score", low), tmp / "low.parquet")
    res = run_eval(tmp / "low.parquet", tmp / "o", EvalConfig(), ground_truth=tmp / "gt.parquet")
    assert res.notes == ["every prediction scores below --score-threshold 0.1 (max 0.07): nothing selected"]
    assert res.variants["score0.1"]["sparsity"]["predictions"] == 0
    out = _cli(["eval", "--predictions", str(tmp / "low.parquet"), "--ground-truth", str(tmp / "gt.parquet"),
                "--out", str(tmp / "ev")], capsys)
    assert "note: every prediction scores below --score-threshold 0.1 (max 0.07): nothing selected" in out
    # A threshold some prediction reaches: no note.
    assert not run_eval(tmp / "low.parquet", tmp / "o2", EvalConfig(Selection(score_threshold=0.05)),
                        ground_truth=tmp / "gt.parquet").notes


def test_recorded_checkpoint_goes_into_meta(files):
    tmp, pred, _ = files
    record = {b"conquer.checkpoint": json.dumps(ORIGIN).encode()}
    pq.write_table(pred.replace_schema_metadata(record), tmp / "ck.parquet")
    meta = run_eval(tmp / "ck.parquet", tmp / "o", EvalConfig(), ground_truth=tmp / "gt.parquet").variants[
        "score0.1"]["meta"]
    assert {k: meta[k] for k in ORIGIN} == ORIGIN
    # An explicit meta (eval --checkpoint) wins over the file's record.
    meta = run_eval(tmp / "ck.parquet", tmp / "o", EvalConfig(), ground_truth=tmp / "gt.parquet",
                    meta={"checkpoint": "other.pt"}).variants["score0.1"]["meta"]
    assert meta["checkpoint"] == "other.pt"
    # Files without the record (other detectors, older versions) have no checkpoint.
    meta = run_eval(tmp / "pred.parquet", tmp / "o", EvalConfig(), ground_truth=tmp / "gt.parquet").variants[
        "score0.1"]["meta"]
    assert "checkpoint" not in meta and "config_sha256" not in meta
    pq.write_table(pred.replace_schema_metadata({b"conquer.checkpoint": b'{"checkpoint": 1}'}), tmp / "bad.parquet")
    with pytest.raises(DataError, match="malformed conquer.checkpoint metadata"):
        run_eval(tmp / "bad.parquet", tmp / "o", EvalConfig(), ground_truth=tmp / "gt.parquet")


def test_blank_label_is_a_usage_error(files, capsys):
    tmp, _, _ = files
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--predictions", str(tmp / "pred.parquet"), "--ground-truth", str(tmp / "gt.parquet"),
              "--label", " ", "--out", str(tmp / "ev")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--label" in err and "non-empty" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp / "ev").exists()
