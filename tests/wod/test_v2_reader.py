"""The WOD v2 reader and writer: the same frames as the v1 reader, streaming, and damaged inputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.errors import DataError
from conquer.wod import decode_frame, read_records
from conquer.wod import v2_schema as v2
from conquer.wod.v2_reader import V2Segment, count_frames, find_v2_segments, is_v2_root, iter_frames, iter_labels
from conquer.wod.v2_writer import V2SegmentWriter


def write_v2(segments: list[Path], root: Path) -> list[V2Segment]:
    """The v1 segments rewritten as a v2 root by our writer."""
    for seg in segments:
        records = [r for _, r in read_records(seg)]
        with V2SegmentWriter(root, decode_frame(records[0], returns=(1,)).segment) as w:
            for r in records:
                w.write(r)
    return find_v2_segments(root)


@pytest.fixture(scope="module")
def v2_root(tiny_segments, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("v2") / "training"
    write_v2(tiny_segments, root)
    return root


def _assert_same(fd, ref) -> None:
    assert fd.frame_id == ref.frame_id and fd.segment == ref.segment
    np.testing.assert_array_equal(fd.pose, ref.pose)
    for name in ("points", "nlz", "lidar", "return_index"):
        np.testing.assert_array_equal(getattr(fd, name), getattr(ref, name), err_msg=name)
    assert fd.labels.keys() == ref.labels.keys()
    for k, v in ref.labels.items():
        np.testing.assert_array_equal(fd.labels[k], v, err_msg=k)


@pytest.mark.parametrize("returns", [(1, 2), (1,), (2,)])
def test_same_frames_as_the_v1_reader(v2_root, tiny_segments, returns):
    segs = find_v2_segments(v2_root)
    assert len(segs) == 3 and is_v2_root(v2_root) and not is_v2_root(tiny_segments[0].parent)
    v1 = {}
    for s in tiny_segments:
        frames = [decode_frame(r, returns) for _, r in read_records(s)]
        v1[frames[0].segment] = frames
    for seg in segs:
        frames = list(iter_frames(seg, returns))
        assert [i for i, _ in frames] == [0, 1, 2] and count_frames(seg) == 3
        for (_, fd), ref in zip(frames, v1[seg.name], strict=True):
            _assert_same(fd, ref)


def test_stride_and_no_labels(v2_root):
    seg = find_v2_segments(v2_root)[0]
    every = list(iter_frames(seg))
    strided = list(iter_frames(seg, stride=2, with_labels=False))
    assert [i for i, _ in strided] == [0, 2]
    np.testing.assert_array_equal(strided[1][1].points, every[2][1].points)
    assert all(len(fd.labels["boxes"]) == 0 for _, fd in strided) and len(every[0][1].labels["boxes"])


def _copy(v2_root: Path, tmp_path: Path) -> tuple[Path, V2Segment]:
    root = tmp_path / "v2"
    shutil.copytree(v2_root, root)
    return root, find_v2_segments(root)[0]


def test_frames_spanning_row_groups(v2_root, tmp_path):
    # Official files may group rows freely: 3 rows per group splits every 5-laser frame across groups.
    root, seg = _copy(v2_root, tmp_path)
    ref = [fd for _, fd in iter_frames(seg)]
    for component, rows in ((v2.LIDAR, 3), (v2.LIDAR_POSE, 2)):
        table = pq.read_table(seg.file(component))
        pq.write_table(table, seg.file(component), row_group_size=rows)
    assert pq.ParquetFile(seg.file(v2.LIDAR)).num_row_groups == 5
    for (_, fd), want in zip(iter_frames(seg), ref, strict=True):
        _assert_same(fd, want)


def test_rows_in_any_order(v2_root, tmp_path):
    # Official v2 files need not order lidar and lidar_pose alike: lidar grouped by laser here, poses reversed.
    root, seg = _copy(v2_root, tmp_path)
    ref = [fd for _, fd in iter_frames(seg)]
    lidar = pq.read_table(seg.file(v2.LIDAR))
    pq.write_table(lidar.sort_by([(v2.LASER, "descending"), (v2.TIMESTAMP, "descending")]), seg.file(v2.LIDAR))
    poses = pq.read_table(seg.file(v2.LIDAR_POSE))
    pq.write_table(poses.take(pa.array(range(len(poses) - 1, -1, -1))), seg.file(v2.LIDAR_POSE))
    for (_, fd), want in zip(iter_frames(seg), ref, strict=True):
        _assert_same(fd, want)
    assert [i for i, _ in iter_frames(seg, stride=2)] == [0, 2]


def _error(seg: V2Segment) -> str:
    with pytest.raises(DataError) as info:
        list(iter_frames(seg))
    assert "\n" not in str(info.value)
    return str(info.value)


def test_missing_component_folder_and_file(v2_root, tmp_path):
    root, seg = _copy(v2_root, tmp_path)
    seg.file(v2.LIDAR_POSE).unlink()
    msg = _error(seg)
    assert str(seg.file(v2.LIDAR_POSE)) in msg and "no lidar_pose component file" in msg
    shutil.rmtree(root / v2.CALIBRATION)
    with pytest.raises(DataError, match="without the component folder.s. lidar_calibration/"):
        find_v2_segments(root)


def test_frames_that_do_not_join(v2_root, tmp_path):
    _, seg = _copy(v2_root, tmp_path)
    poses = pq.read_table(seg.file(v2.VEHICLE_POSE))
    pq.write_table(poses.slice(1), seg.file(v2.VEHICLE_POSE))
    msg = _error(seg)
    assert "not in the vehicle_pose component" in msg and str(seg.file(v2.VEHICLE_POSE)) in msg
    pq.write_table(poses, seg.file(v2.VEHICLE_POSE))
    calib = pq.read_table(seg.file(v2.CALIBRATION))
    pq.write_table(calib.slice(1), seg.file(v2.CALIBRATION))  # the TOP calibration gone
    assert "laser 1 has no row in the lidar_calibration component" in _error(seg)
    pq.write_table(calib, seg.file(v2.CALIBRATION))
    pose = pq.read_table(seg.file(v2.LIDAR_POSE))
    pq.write_table(pose.slice(0, 1), seg.file(v2.LIDAR_POSE))
    assert "the TOP lidar has no row in the lidar_pose component" in _error(seg)


def test_labels_alone_are_those_of_the_frames_and_join_as_they_do(v2_root, tmp_path):
    """iter_labels gives iter_frames' labels for every frame without a range image, and refuses boxes of
    frames the lidar component lacks as iter_frames does."""
    _, seg = _copy(v2_root, tmp_path)
    frames = list(iter_frames(seg))
    labels = list(iter_labels(seg))
    assert [ts for ts, _ in labels] == [f.timestamp_micros for _, f in frames]
    for (_, got), (_, frame) in zip(labels, frames):
        for key in ("boxes", "label", "num_points", "difficulty", "id"):
            np.testing.assert_array_equal(got[key], frame.labels[key])
    boxes = pq.read_table(seg.file(v2.BOX))
    ts = boxes.column(v2.TIMESTAMP).to_numpy().copy()
    ts[0] += 1  # a box of a frame the lidar component has not
    pq.write_table(boxes.set_column(boxes.schema.get_field_index(v2.TIMESTAMP), v2.TIMESTAMP, pa.array(ts)),
                   seg.file(v2.BOX))
    for read in (iter_labels, iter_frames):
        with pytest.raises(DataError, match="box component: 1 frame.*not in the lidar component"):
            list(read(seg))


@pytest.mark.parametrize("how", ["truncated", "not_parquet"])
def test_damaged_file(v2_root, tmp_path, how):
    _, seg = _copy(v2_root, tmp_path)
    path = seg.file(v2.LIDAR)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if how == "truncated" else b"PK\x03\x04 a zip file, say")
    msg = _error(seg)
    assert msg.startswith(f"{path}: lidar component: not a readable parquet file")


def test_wrong_schema(v2_root, tmp_path):
    _, seg = _copy(v2_root, tmp_path)
    path = seg.file(v2.LIDAR)
    table = pq.read_table(path)
    values = v2.range_image_column(v2.LIDAR, 1, "values")
    pq.write_table(table.rename_columns([c.replace("[LiDARComponent]", "[Lidar]") for c in table.column_names]),
                   path)
    assert f"lidar component: no column {values!r} (not the WOD v2 schema)" in _error(seg)
    # What other writers vary and pyarrow reads alike passes: large strings, dictionary-encoded names.
    j = table.schema.get_field_index(v2.SEGMENT)
    names = table.column(v2.SEGMENT)
    for other in (names.cast(pa.large_string()), names.dictionary_encode()):
        pq.write_table(table.set_column(j, v2.SEGMENT, other), path)
        assert len(list(iter_frames(seg))) == 3
    i = table.schema.get_field_index(v2.LASER)
    pq.write_table(table.set_column(i, v2.LASER, table.column(v2.LASER).cast(pa.string())), path)
    assert "column 'key.laser_name' is string, the WOD v2 schema has int8" in _error(seg)


def test_writer_leaves_nothing_on_error(tiny_segments, tmp_path):
    records = [r for _, r in read_records(tiny_segments[0])]
    with pytest.raises(DataError, match="written to segment"):
        with V2SegmentWriter(tmp_path, "another_segment") as w:
            w.write(records[0])
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]
