"""`export_wod_bin`: predictions parquet -> WOD ``Objects`` file, read back with our proto subset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.box_table import BOX_COLUMNS
from conquer.errors import ConquerError, DataError
from conquer.eval import export as export_mod
from conquer.eval.export import export_wod_bin
from conquer.frame_id import split_frame_id
from conquer.wod.protos import Label
from conquer.wod.submission_protos import Object, Objects

SEGMENTS = ("10203656353524179475_7625_000_7645_000", "segment-b")
# WOD-sized timestamps, plus 10: its varint is the single byte 0x0A, a trailing '\n' if it came last.
STAMPS = (1557845339697530, 1557845339797530, 10)


def make_predictions(n: int = 9, seed: int = 0, last_stamp: int = 10) -> pa.Table:
    """n predictions over a few frames; labels 1/2/4, scores incl. 0 and 1; the last row's frame has `last_stamp`."""
    rng = np.random.default_rng(seed)
    fids = [f"{SEGMENTS[i % 2]}/{STAMPS[i % 3]}" for i in range(n)]
    fids[-1] = f"{SEGMENTS[0]}/{last_stamp}"
    box = rng.normal(size=(n, 7)) * [30, 30, 1, 1, 1, 1, 3] + [0, 0, 0, 4, 2, 1.5, 0]
    score = rng.uniform(size=n)
    score[:2] = [0.0, 1.0]
    return pa.table({"frame_id": fids, **{c: box[:, k] for k, c in enumerate(BOX_COLUMNS)},
                     "score": score, "label": np.resize(np.array([1, 2, 4], np.int64), n)})


def parse_bytes(data: bytes) -> Objects:
    msg = Objects()
    msg.ParseFromString(data)
    return msg


def parse(path: Path) -> Objects:
    return parse_bytes(path.read_bytes())


def check_objects(msg: Objects, table: pa.Table) -> None:
    """Every field of every object matches its row (score as the proto's float32)."""
    rows = table.to_pylist()
    assert len(msg.objects) == len(rows)
    for i, (o, r) in enumerate(zip(msg.objects, rows)):
        seg, ts = split_frame_id(r["frame_id"])
        assert o.context_name == seg and o.frame_timestamp_micros == ts
        assert o.score == np.float32(r["score"])
        assert not o.HasField("overlap_with_nlz") and not o.HasField("camera_name")
        b = o.object.box
        assert (b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading) == tuple(
            r[c] for c in BOX_COLUMNS
        )
        assert o.object.type == r["label"] and o.object.id == str(i)
        assert [f.name for f, _ in o.object.ListFields()] == ["box", "type", "id"]


def test_round_trip_every_field(tmp_path):
    table = make_predictions()
    pq.write_table(table, tmp_path / "p.parquet")
    assert export_wod_bin(tmp_path / "p.parquet", tmp_path / "sub" / "p.bin") == table.num_rows
    check_objects(parse(tmp_path / "sub" / "p.bin"), table)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["p.bin"]


def test_object_is_the_wod_label():
    assert Object.DESCRIPTOR.fields_by_name["object"].message_type is Label.DESCRIPTOR
    assert Object.DESCRIPTOR.full_name == "waymo.open_dataset.Object"
    numbers = {f.name: f.number for f in Object.DESCRIPTOR.fields}
    assert numbers == {"object": 1, "score": 2, "overlap_with_nlz": 3, "context_name": 4,
                       "frame_timestamp_micros": 5, "camera_name": 6}
    assert Object().score == 1.0  # the official default


@pytest.mark.parametrize("last_stamp", [10, 1557845339697530])
def test_no_trailing_newline_and_chunks(tmp_path, monkeypatch, last_stamp):
    """Chunked writing equals one Objects message; the file never ends in 0x0A (create_submission strips it)."""
    table = make_predictions(n=7, last_stamp=last_stamp)
    pq.write_table(table, tmp_path / "p.parquet")
    export_wod_bin(tmp_path / "p.parquet", tmp_path / "one.bin")
    monkeypatch.setattr(export_mod, "_CHUNK", 3)
    export_wod_bin(tmp_path / "p.parquet", tmp_path / "chunked.bin")
    data = (tmp_path / "one.bin").read_bytes()
    assert data == (tmp_path / "chunked.bin").read_bytes()
    assert not data.endswith(b"\n")
    msg = parse(tmp_path / "one.bin")
    check_objects(msg, table)
    canonical = msg.SerializeToString()
    assert len(canonical) == len(data)
    assert (canonical == data) == (last_stamp != 10)  # re-encoded only where needed
    check_objects(parse_bytes(data[:-1] if data.endswith(b"\n") else data), table)


def test_float_labels_and_empty(tmp_path):
    table = make_predictions(n=4)
    table = table.set_column(table.column_names.index("label"), "label", pa.array([1.0, 2.0, 4.0, 1.0]))
    pq.write_table(table, tmp_path / "p.parquet")
    assert export_wod_bin(tmp_path / "p.parquet", tmp_path / "p.bin") == 4
    assert [o.object.type for o in parse(tmp_path / "p.bin").objects] == [1, 2, 4, 1]
    pq.write_table(table.slice(0, 0), tmp_path / "e.parquet")
    assert export_wod_bin(tmp_path / "e.parquet", tmp_path / "e.bin") == 0
    assert (tmp_path / "e.bin").read_bytes() == b""


def _bad(tmp_path: Path, table: pa.Table) -> str:
    pq.write_table(table, tmp_path / "bad.parquet")
    out = tmp_path / "out.bin"
    out.write_bytes(b"previous")
    with pytest.raises(DataError) as exc:
        export_wod_bin(tmp_path / "bad.parquet", out)
    msg = str(exc.value)
    assert "\n" not in msg and str(tmp_path / "bad.parquet") in msg
    # Nothing written: the previous file is untouched, no temp file is left.
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.parquet", "out.bin"]
    return msg


def test_bad_inputs(tmp_path):
    t = make_predictions()
    assert "lacks column(s) score" in _bad(tmp_path, t.drop(["score"]))
    lab = t.set_column(t.column_names.index("label"), "label", pa.array([1, 2, 3] * 3))
    assert "unknown label 3 in 3 row(s)" in _bad(tmp_path, lab)
    x = t.column("x").to_numpy().copy()
    x[4] = np.nan
    assert "NaN/inf box values (first: row 4" in _bad(tmp_path, t.set_column(1, "x", pa.array(x)))
    s = t.column("score").to_numpy().copy()
    s[5] = 1.5
    assert "score outside [0, 1]" in _bad(tmp_path, t.set_column(t.column_names.index("score"), "score", pa.array(s)))
    fids = t.column("frame_id").to_pylist()
    fids[2] = "no-timestamp"
    assert "not a frame id" in _bad(tmp_path, t.set_column(0, "frame_id", pa.array(fids)))
    fids[2] = None
    assert "missing frame_id (first: row 2)" in _bad(tmp_path, t.set_column(0, "frame_id", pa.array(fids)))
    assert "expected strings" in _bad(tmp_path, t.set_column(0, "frame_id", pa.array(range(9))))


def test_missing_input_and_dir_output(tmp_path):
    with pytest.raises(ConquerError, match="not found"):
        export_wod_bin(tmp_path / "nope.parquet", tmp_path / "o.bin")
    pq.write_table(make_predictions(), tmp_path / "p.parquet")
    with pytest.raises(ConquerError, match="is a directory"):
        export_wod_bin(tmp_path / "p.parquet", tmp_path)


def test_atomic_on_write_failure(tmp_path, monkeypatch):
    """A failure after part of the file was written leaves no output and no temp file."""
    pq.write_table(make_predictions(n=9), tmp_path / "p.parquet")
    calls = []
    real = export_mod._chunk

    def failing(*args):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return real(*args)

    monkeypatch.setattr(export_mod, "_CHUNK", 4)
    monkeypatch.setattr(export_mod, "_chunk", failing)
    with pytest.raises(OSError, match="disk full"):
        export_wod_bin(tmp_path / "p.parquet", tmp_path / "o.bin")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.parquet"]
