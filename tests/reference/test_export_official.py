"""`conquer export --format wod-bin` files parse with the official ``metrics_pb2.Objects``."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from conquer.box_table import BOX_COLUMNS
from conquer.eval.export import export_wod_bin
from conquer.frame_id import split_frame_id
from tests.eval.test_export import make_predictions
from tests.reference.conftest import run_reference

pytestmark = pytest.mark.reference
TYPE_NAMES = {1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 4: "TYPE_CYCLIST"}


# 10 as the last timestamp: the last object is re-encoded so the file does not end in '\n'.
@pytest.mark.parametrize("last_stamp", [10, 1557845339697530])
def test_official_parse_matches_parquet(tmp_path, reference_python, last_stamp):
    table = make_predictions(n=12, seed=3, last_stamp=last_stamp)
    pq.write_table(table, tmp_path / "p.parquet")
    assert export_wod_bin(tmp_path / "p.parquet", tmp_path / "p.bin") == 12
    run_reference(reference_python, "official_read_objects.py", str(tmp_path / "p.bin"), str(tmp_path / "p.json"))
    got = json.loads((tmp_path / "p.json").read_text())
    assert got["unknown_fields"] == 0 and got["no_label_zone_objects"] == 0
    assert got["create_submission_equal"]
    rows = table.to_pylist()
    assert len(got["objects"]) == len(rows)
    for i, (o, r) in enumerate(zip(got["objects"], rows)):
        seg, ts = split_frame_id(r["frame_id"])
        assert sorted(o["present"]) == ["context_name", "frame_timestamp_micros", "object", "score"]
        assert o["label_present"] == ["box", "type", "id"]
        assert o["box"] == [r[c] for c in BOX_COLUMNS]  # doubles, bit-exact
        assert o["type"] == r["label"] and o["type_name"] == TYPE_NAMES[r["label"]]
        assert o["id"] == str(i)
        assert o["score"] == float(np.float32(r["score"]))
        assert o["context_name"] == seg and o["frame_timestamp_micros"] == ts
        assert o["overlap_with_nlz"] is False and o["camera_name"] == 0
