"""The box-table format: the predict record, schema-only reads, atomic writes, the GT frame list."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.box_table import (
    PREDICT_META,
    PredictionSource,
    listed_frame_ids,
    read_schema_metadata,
    write_ground_truth,
    write_parquet_atomic,
)
from conquer.errors import DataError

REPO = Path(__file__).resolve().parents[2]


def test_prediction_source_round_trip():
    src = PredictionSource(top_n=300, score_floor=0.1, pairs_per_frame=900)
    assert PredictionSource.from_metadata({PREDICT_META: src.to_json()}, "p.parquet") == src
    assert PredictionSource.from_metadata(None, "p.parquet") is None
    assert PredictionSource.from_metadata({b"other": b"1"}, "p.parquet") is None
    with pytest.raises(DataError, match="malformed conquer.predict metadata"):
        PredictionSource.from_metadata({PREDICT_META: b'{"top_n": 3}'}, "p.parquet")
    assert not src.holds_all_pairs() and PredictionSource(900, 0.1, 900).holds_all_pairs()


def test_schema_metadata_without_reading_rows(tmp_path):
    assert read_schema_metadata(tmp_path / "missing.parquet") is None
    (tmp_path / "empty.parquet").write_bytes(b"")
    assert read_schema_metadata(tmp_path / "empty.parquet") is None
    (tmp_path / "text.parquet").write_text("frame_id\n")
    assert read_schema_metadata(tmp_path / "text.parquet") is None
    table = pa.table({"x": [1.0]}).replace_schema_metadata({PREDICT_META: b"{}"})
    write_parquet_atomic(table, tmp_path / "sub" / "t.parquet")
    assert read_schema_metadata(tmp_path / "sub" / "t.parquet")[PREDICT_META] == b"{}"
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["t.parquet"]  # no temp file left


def test_ground_truth_lists_frames_without_objects(tmp_path):
    table = pa.table({"frame_id": ["s/1", "s/1"], "x": [0.0, 1.0]})
    write_ground_truth(table, ["s/0", "s/1", "s/2"], tmp_path / "gt.parquet")
    assert listed_frame_ids(pq.read_table(tmp_path / "gt.parquet")) == ["s/0", "s/1", "s/2"]
    assert listed_frame_ids(table) == []


def test_inference_needs_nothing_of_eval():
    code = "import sys, conquer.inference; print(sorted(m for m in sys.modules if m.startswith('conquer.eval')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_prediction_file_without_rows_scores_zero(tmp_path):
    """No predictions at all is a valid (if poor) submission: AP 0, never a traceback."""
    from conquer.eval.evaluate import run_eval
    from conquer.eval.selection import EvalConfig
    from tests.support.stress_frames import ground_truth_table, prediction_table, random_frames

    d = random_frames(3, seed=4)
    frame_ids = [f"seg/{i}" for i in range(3)]
    write_ground_truth(ground_truth_table(d, frame_ids), frame_ids, tmp_path / "gt.parquet")
    empty = prediction_table(d, frame_ids).slice(0, 0)
    pq.write_table(empty, tmp_path / "p.parquet")
    result = run_eval(tmp_path / "p.parquet", tmp_path / "ev", EvalConfig(), ground_truth=tmp_path / "gt.parquet")
    m = result.variants["score0.1"]
    assert m["LEVEL_2"]["mAP"] == 0.0 and m["sparsity"]["predictions"] == 0
