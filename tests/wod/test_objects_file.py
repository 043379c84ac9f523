"""`read_objects`: WOD Objects files -> columns, compiled decoder and protobuf path alike, streamed."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from conquer.wod import objects_file
from conquer.wod.objects_file import ObjectsFileError, read_objects
from conquer.wod.submission_protos import Objects

FIELDS = ("box", "score", "type", "difficulty", "num_points", "timestamp", "present", "context", "id")


def _varied(n: int = 600, seed: int = 0) -> bytes:
    """Objects with every field present or absent in turn, negatives, UTF-8, unknown fields and a
    top-level field 2 record (no_label_zone_objects) between the objects."""
    rng = np.random.default_rng(seed)
    msg = Objects()
    for i in range(n):
        o = msg.objects.add()
        if i % 7:
            o.score = float(rng.random())
        if i % 23:
            o.context_name = f"segment-{i % 5}_é"
        if i % 11:
            o.frame_timestamp_micros = 1_557_845_339_697_530 + i // 10 if i % 13 else -5
        o.overlap_with_nlz = bool(i % 2)
        o.camera_name = i % 3
        if i % 17:
            lab = o.object
            lab.type = int(rng.integers(0, 5))
            lab.id = f"obj-{i}"
            if i % 3:
                lab.detection_difficulty_level = int(rng.integers(0, 3))
            lab.num_lidar_points_in_box = int(rng.integers(-2, 500))
            lab.metadata.speed_x = 1.5
            if i % 19:
                b = lab.box
                b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading = rng.normal(size=7)
    # One Objects message per object serializes to exactly that object's record (field 1).
    records = [Objects(objects=[o]).SerializeToString() for o in msg.objects]
    nlz = b"\x12\x03\x22\x01a"  # field 2 (an Object with context_name "a"): skipped
    half = len(records) // 2
    return b"".join(records[:half]) + nlz + b"".join(records[half:])


def _columns(path, chunk_bytes: int) -> dict:
    parts = list(read_objects(path, chunk_bytes))
    out = {}
    for f in FIELDS:
        vals = [getattr(p, f) for p in parts]
        out[f] = pa.concat_arrays(vals).to_pylist() if isinstance(vals[0], pa.Array) else np.concatenate(vals)
    return out


@pytest.fixture
def protobuf_path(monkeypatch):
    monkeypatch.setattr(objects_file, "_KERNEL", None)


def _expected(data: bytes) -> dict:
    """The protobuf library's reading of the same bytes, field by field."""
    objs = Objects.FromString(data).objects
    return {
        # The doubles rounded to float32 (the metric's precision) by numpy.
        "box": np.array([(o.object.box.center_x, o.object.box.center_y, o.object.box.center_z, o.object.box.length,
                          o.object.box.width, o.object.box.height, o.object.box.heading) for o in objs]
                        ).reshape(-1, 7).astype(np.float32),
        "score": np.array([o.score for o in objs], np.float32),
        "type": np.array([o.object.type for o in objs]),
        "difficulty": np.array([o.object.detection_difficulty_level for o in objs]),
        "num_points": np.array([o.object.num_lidar_points_in_box for o in objs]),
        "timestamp": np.array([o.frame_timestamp_micros for o in objs]),
        "context": [o.context_name for o in objs],
        "id": [o.object.id for o in objs],
        "has_box": np.array([o.object.HasField("box") for o in objs]),
    }


def _assert_matches(got: dict, want: dict) -> None:
    for f in ("box", "score", "type", "difficulty", "num_points", "timestamp"):
        np.testing.assert_array_equal(got[f], want[f], err_msg=f)
    assert got["context"] == want["context"] and got["id"] == want["id"]
    np.testing.assert_array_equal((got["present"] & objects_file.PRESENT_BOX) > 0, want["has_box"])


def test_the_compiled_decoder_is_built():
    assert objects_file.kernel_built()


@pytest.mark.parametrize("chunk_bytes", [1 << 20, 997, 64])
def test_both_paths_read_what_the_protobuf_library_reads(tmp_path, monkeypatch, chunk_bytes):
    data = _varied()
    path = tmp_path / "o.bin"
    path.write_bytes(data)
    want = _expected(data)
    kernel = _columns(path, chunk_bytes)
    _assert_matches(kernel, want)
    monkeypatch.setattr(objects_file, "_KERNEL", None)
    plain = _columns(path, chunk_bytes)
    _assert_matches(plain, want)
    np.testing.assert_array_equal(kernel["present"], plain["present"])


def test_repeated_fields_merge_as_protobuf_does(tmp_path):
    """A message field given twice merges, a scalar or string given twice: the last wins."""
    a, b = Objects(), Objects()
    o = a.objects.add()
    o.context_name, o.score, o.object.box.center_x, o.object.id = "first", 0.25, 1.0, "x"
    o2 = b.objects.add()
    o2.context_name, o2.object.box.length, o2.object.id = "second", 4.0, "longer-id"
    one = a.SerializeToString()
    two = b.SerializeToString()
    # The two records' bodies as one object: body(a) + body(b) under one key.
    body = one[2:] + two[2:]
    data = b"\x0a" + bytes([len(body)]) + body
    (tmp_path / "m.bin").write_bytes(data)
    got = _columns(tmp_path / "m.bin", 1 << 20)
    assert got["context"] == ["second"] and got["id"] == ["longer-id"]
    assert got["box"][0, 0] == 1.0 and got["box"][0, 3] == 4.0 and got["score"][0] == np.float32(0.25)
    _assert_matches(got, _expected(data))


def test_enum_values_outside_their_enum_are_unknown_fields(tmp_path, monkeypatch):
    """proto2 enums are closed: type 9 or difficulty 7 on the wire set nothing, to the library and to us."""
    label = b"\x18\x09" + b"\x28\x07" + b"\x38\x03"  # type 9, detection_difficulty_level 7, 3 points
    body = b"\x0a" + bytes([len(label)]) + label
    data = b"\x0a" + bytes([len(body)]) + body
    (tmp_path / "e.bin").write_bytes(data)
    got = _columns(tmp_path / "e.bin", 1 << 20)
    assert got["type"].tolist() == [0] and got["difficulty"].tolist() == [0] and got["num_points"].tolist() == [3]
    assert not got["present"][0] & objects_file.PRESENT_TYPE
    _assert_matches(got, _expected(data))
    monkeypatch.setattr(objects_file, "_KERNEL", None)
    plain = _columns(tmp_path / "e.bin", 1 << 20)
    np.testing.assert_array_equal(plain["present"], got["present"])


@pytest.mark.parametrize("kernel", [True, False])
def test_damage_is_an_error_naming_where(tmp_path, monkeypatch, kernel):
    if not kernel:
        monkeypatch.setattr(objects_file, "_KERNEL", None)
    data = _varied(200)
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[: len(data) - 7])
    with pytest.raises(ObjectsFileError, match=r"byte \d+: the last record runs past the end .*truncated"):
        list(read_objects(cut, 256))
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(b"\x0f\xff\xff garbage")
    with pytest.raises(ObjectsFileError, match="byte 0: not an Objects record"):
        list(read_objects(garbage))
    # A well-framed object whose body is damaged: a field running past the object's end.
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x0a\x04\x22\x05ab")
    with pytest.raises(ObjectsFileError, match=r"object 0 \(byte 0\): malformed"):
        list(read_objects(bad))


def test_an_empty_file_has_no_objects(tmp_path):
    (tmp_path / "e.bin").write_bytes(b"")
    assert list(read_objects(tmp_path / "e.bin")) == []


def _frames(spec: list[tuple[str | None, int | None]]) -> bytes:
    """One object per (context_name, frame_timestamp_micros); None leaves the field unset."""
    msg = Objects()
    for ctx, ts in spec:
        o = msg.objects.add()
        o.object.box.length = 1.0
        if ctx is not None:
            o.context_name = ctx
        if ts is not None:
            o.frame_timestamp_micros = ts
    return msg.SerializeToString()


@pytest.mark.parametrize("kernel", [True, False])
def test_frames_come_per_run_of_consecutive_objects(tmp_path, monkeypatch, kernel):
    """A run is consecutive objects of one context and timestamp; a field left unset is not the same as
    one set to its default, and a frame seen again later opens a new run."""
    if not kernel:
        monkeypatch.setattr(objects_file, "_KERNEL", None)
    spec = [("a", 1), ("a", 1), ("a", 2), ("b", 2), ("b", 2), ("", 2), (None, 2), (None, 2), ("b", 0),
            ("b", None), ("a", 1), ("ab", 1), ("a", 1)]
    (tmp_path / "r.bin").write_bytes(_frames(spec))
    (cols,) = read_objects(tmp_path / "r.bin")
    assert cols.run_start.tolist() == [0, 2, 3, 5, 6, 8, 9, 10, 11, 12, 13]
    assert cols.run_context.to_pylist() == ["a", "a", "b", "", "", "b", "b", "a", "ab", "a"]
    assert cols.run_timestamp.tolist() == [1, 2, 2, 2, 2, 0, 0, 1, 1, 1]
    assert cols.context.to_pylist() == [c or "" for c, _ in spec]
    assert cols.timestamp.tolist() == [t or 0 for _, t in spec]
    assert [cols.run_of(r) for r in range(len(spec))] == [0, 0, 1, 2, 2, 3, 4, 4, 5, 6, 7, 8, 9]


@pytest.mark.parametrize("kernel", [True, False])
def test_ids_are_left_unread_when_not_wanted(tmp_path, monkeypatch, kernel):
    if not kernel:
        monkeypatch.setattr(objects_file, "_KERNEL", None)
    data = _varied(50)
    (tmp_path / "v.bin").write_bytes(data)
    (with_ids,) = read_objects(tmp_path / "v.bin")
    (without,) = read_objects(tmp_path / "v.bin", ids=False)
    assert without.id is None and with_ids.id.to_pylist() == _expected(data)["id"]
    np.testing.assert_array_equal(without.box, with_ids.box)
    assert without.run_context.equals(with_ids.run_context)


@pytest.mark.parametrize("kernel", [True, False])
def test_boxes_round_to_float32_as_numpy_does(tmp_path, monkeypatch, kernel):
    """Doubles between float32 values, halfway cases and values past float32's range (inf)."""
    if not kernel:
        monkeypatch.setattr(objects_file, "_KERNEL", None)
    rng = np.random.default_rng(3)
    f = np.float32(rng.normal(size=200) * 100)
    halfway = (f.astype(np.float64) + np.nextafter(f, np.inf).astype(np.float64)) / 2
    values = np.r_[rng.normal(size=300) * 1e3, halfway, 3.5e38, -1e300, 1e-46, 5e-324]
    msg = Objects()
    for v in values:
        msg.objects.add().object.box.heading = v
    (tmp_path / "f.bin").write_bytes(msg.SerializeToString())
    (cols,) = read_objects(tmp_path / "f.bin")
    with np.errstate(over="ignore"):
        np.testing.assert_array_equal(cols.box[:, 6], values.astype(np.float32))
