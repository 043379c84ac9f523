"""`prepare`: cache contents, parallelism, resume, refusals and damaged inputs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conquer.config import config_from_dict
from conquer.data.cache import SCHEMA_VERSION, CacheSplit, read_file_metadata
from conquer.data.gt_database import read_gt_database
from conquer.data.prepare import prepare
from conquer.data.voxelize import voxelize
from conquer.errors import CacheMismatchError, ConquerError, DataError
from conquer.frame_id import frame_rng
from conquer.wod import decode_frame, protos, read_records
from conquer.wod.tfrecord import RecordWriter, encode_record

REPO = Path(__file__).resolve().parents[2]


def _raw(tmp_path, segments) -> Path:
    raw = tmp_path / "raw"
    raw.mkdir()
    for s in segments:
        shutil.copy(s, raw / s.name)
    return raw


def _no_temps(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


def test_cache_contents_match_reader(tmp_path, tiny_segments, small_cfg):
    summary = prepare(_raw(tmp_path, tiny_segments), tmp_path / "cache", "train", small_cfg, workers=1)
    assert len(summary.prepared) == 3 and summary.frames == 9
    cache = CacheSplit(tmp_path / "cache" / "train", expect=small_cfg.voxel)
    assert len(cache) == 9 and cache.has_labels
    records = [r for s in sorted(tiny_segments) for _, r in read_records(s)]
    by_id = {decode_frame(r).frame_id: decode_frame(r) for r in records}
    assert set(cache.frame_ids) == set(by_id)
    for fid in cache.frame_ids[:4]:
        got, want = cache.read_frame(fid), by_id[fid]
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.point_nlz, want.nlz)
        vox = voxelize(want.points, small_cfg.voxel, frame_rng(fid))  # prepare shuffles seeded by the frame id
        np.testing.assert_array_equal(got.voxel_coords, vox.coords)
        np.testing.assert_array_equal(got.voxel_features, vox.features)
        np.testing.assert_array_equal(got.voxel_num_points, vox.num_points)
        np.testing.assert_allclose(got.labels["boxes"], want.labels["boxes"], atol=1e-5)
        for k in ("label", "num_points", "difficulty"):
            np.testing.assert_array_equal(got.labels[k], want.labels[k])
        assert list(got.labels["id"]) == list(want.labels["id"])
        np.testing.assert_allclose(got.pose, want.pose)
    table = cache.labels_table()
    assert table.num_rows == sum(len(f.labels["label"]) for f in by_id.values())
    assert set(table.column_names) >= {"frame_id", "x", "y", "z", "length", "width", "height", "heading",
                                       "label", "num_points", "difficulty"}
    # File metadata and manifest.
    shard = next((tmp_path / "cache" / "train").glob("*.parquet"))
    meta = read_file_metadata(shard)
    assert meta["voxel_fingerprint"] == small_cfg.voxel.fingerprint() and meta["schema_version"] == str(SCHEMA_VERSION)
    assert meta["frame_stride"] == "1" and meta["split"] == "train"
    assert pq.ParquetFile(shard).metadata.row_group(0).column(0).compression == "ZSTD"
    manifest = json.loads((tmp_path / "cache" / "train" / "_manifest.json").read_text())
    assert sum(s["frames"] for s in manifest["shards"].values()) == 9
    assert all(len(s["sha256"]) == 64 for s in manifest["shards"].values())


def test_parallel_equals_serial(tmp_path, tiny_segments, small_cfg):
    raw = _raw(tmp_path, tiny_segments)
    prepare(raw, tmp_path / "a", "val", small_cfg, workers=1)
    prepare(raw, tmp_path / "b", "val", small_cfg, workers=2)
    a, b = CacheSplit(tmp_path / "a" / "val"), CacheSplit(tmp_path / "b" / "val")
    assert a.frame_ids == b.frame_ids
    for i in range(len(a)):
        np.testing.assert_array_equal(a.read_frame(i).voxel_features, b.read_frame(i).voxel_features)


def test_resume_does_no_work(tmp_path, tiny_segments, small_cfg):
    raw = _raw(tmp_path, tiny_segments)
    out = tmp_path / "cache"
    first = prepare(raw, out, "train", small_cfg, workers=2)
    again = prepare(raw, out, "train", small_cfg, workers=2)
    assert again.prepared == [] and sorted(again.resumed) == sorted(first.prepared) and again.frames == 0
    # A deleted or damaged shard is redone, the others are not.
    files = sorted((out / "train").glob("*.parquet"))
    files[0].unlink()
    with open(files[1], "r+b") as f:
        f.seek(100)
        f.write(b"\0\0\0\0")
    third = prepare(raw, out, "train", small_cfg, workers=1)
    assert len(third.prepared) == 2 and len(third.resumed) == 1
    assert len(CacheSplit(out / "train")) == 9


def test_refuses_other_voxel_config(tmp_path, tiny_segments, small_cfg):
    raw = _raw(tmp_path, tiny_segments)
    out = tmp_path / "cache"
    prepare(raw, out, "train", small_cfg)
    other = config_from_dict({"voxel": {"point_cloud_range": [-32, -32, -2, 32, 32, 4],
                                        "voxel_size": [0.25, 0.25, 0.5]}})
    with pytest.raises(CacheMismatchError, match="--overwrite"):
        prepare(raw, out, "train", other)
    with pytest.raises(CacheMismatchError, match="rebuild"):
        CacheSplit(out / "train", expect=other.voxel)
    with pytest.raises(CacheMismatchError, match="stride"):
        prepare(raw, out, "train", small_cfg, frame_stride=2)
    summary = prepare(raw, out, "train", other, overwrite=True)
    assert len(summary.prepared) == 3
    CacheSplit(out / "train", expect=other.voxel)


def test_frame_stride_shards_and_test_split(tmp_path, tiny_segments, small_cfg):
    raw = _raw(tmp_path, tiny_segments)
    s = prepare(raw, tmp_path / "stride", "train", small_cfg, frame_stride=2)
    assert s.frames == 6  # frames 0 and 2 of each 3-frame segment
    a = prepare(raw, tmp_path / "sh", "val", small_cfg, shard=(0, 2))
    b = prepare(raw, tmp_path / "sh", "val", small_cfg, shard=(1, 2))
    assert len(a.prepared) == 2 and len(b.prepared) == 1
    assert len(CacheSplit(tmp_path / "sh" / "val")) == 9  # both shard manifests are read
    t = prepare(raw, tmp_path / "t", "test", small_cfg)
    cache = CacheSplit(tmp_path / "t" / "test")
    assert t.frames == 9 and not cache.has_labels and cache.read_frame(0).labels is None
    assert "gt_boxes" not in pq.read_schema(next((tmp_path / "t" / "test").glob("*.parquet"))).names
    with pytest.raises(ConquerError, match="no labels"):
        cache.labels_table()
    assert not (tmp_path / "t" / "test" / "_gt_database").exists()


def test_gt_database(tmp_path, tiny_segments, small_cfg):
    prepare(_raw(tmp_path, tiny_segments), tmp_path / "c", "train", small_cfg)
    db = read_gt_database(tmp_path / "c" / "train")
    assert db.num_rows > 0
    assert min(db.column("num_points").to_pylist()) >= small_cfg.prepare.gt_database_min_points
    cache = CacheSplit(tmp_path / "c" / "train")
    counts = {}
    for fid in cache.frame_ids:
        lab = cache.read_frame(fid).labels
        for oid, n in zip(lab["id"], lab["num_points"]):
            counts[(fid, oid)] = n
    for row in db.slice(0, 10).to_pylist():
        pts = np.asarray(row["points"], dtype=np.float32)
        assert len(pts) == row["num_points"] == counts[(row["frame_id"], row["object_id"])]
        box = np.asarray(row["box"])
        # Points are stored relative to the box centre and lie inside it.
        local = pts[:, :2] @ np.array([[np.cos(box[6]), -np.sin(box[6])], [np.sin(box[6]), np.cos(box[6])]])
        assert np.all(np.abs(local[:, 0]) <= box[3] / 2 + 1e-4) and np.all(np.abs(pts[:, 2]) <= box[5] / 2 + 1e-4)


def _corrupt_copy(src: Path, dst: Path, how: str) -> int:
    """Damage a copy of a segment; returns the byte offset of the damaged record."""
    data = bytearray(src.read_bytes())
    offsets = [o for o, _ in read_records(src)]
    off = offsets[1]
    if how == "crc":
        data[off + 12 + 40] ^= 0xFF
    elif how == "truncate":
        data = data[: off + 100]
    dst.write_bytes(bytes(data))
    return off


@pytest.mark.parametrize("how", ["crc", "truncate"])
def test_damaged_segment(tmp_path, tiny_segments, small_cfg, how):
    raw = _raw(tmp_path, tiny_segments[:2])
    bad = raw / "segment-bad_with_camera_labels.tfrecord"
    off = _corrupt_copy(tiny_segments[2], bad, how)
    out = tmp_path / "cache"
    with pytest.raises(DataError) as info:
        prepare(raw, out, "train", small_cfg, workers=1)
    assert str(bad) in str(info.value) and f"at byte {off}" in str(info.value)
    assert _no_temps(out)
    # The bad segment left nothing; segments finished before it are kept.
    names = {p.stem for p in (out / "train").glob("*.parquet")}
    bad_name = decode_frame(next(read_records(tiny_segments[2]))[1]).segment
    assert bad_name not in names
    summary = prepare(raw, out, "train", small_cfg, workers=2, skip_corrupt=True)
    assert [Path(f).name for f, _ in summary.skipped] == [bad.name]
    assert len(CacheSplit(out / "train")) == 6 and _no_temps(out)


def test_not_a_tfrecord_and_frame_without_lidar(tmp_path, tiny_segments, small_cfg):
    raw = _raw(tmp_path, tiny_segments[:1])
    (raw / "notes.tfrecord").write_text("hello, I am not a TFRecord file at all\n")
    with pytest.raises(DataError, match="notes.tfrecord at byte 0: not a TFRecord file"):
        prepare(raw, tmp_path / "c1", "train", small_cfg)
    (raw / "notes.tfrecord").unlink()
    frame = protos.Frame()
    frame.context.name = "nolidar"
    frame.timestamp_micros = 5
    with RecordWriter(raw / "nolidar.tfrecord") as w:
        w.write(frame.SerializeToString())
    with pytest.raises(DataError, match="nolidar.tfrecord at byte 0: frame 0: frame has no lidar"):
        prepare(raw, tmp_path / "c2", "train", small_cfg)
    (raw / "empty.tfrecord").write_bytes(b"")
    s = prepare(raw, tmp_path / "c3", "train", small_cfg, skip_corrupt=True)
    assert sorted(Path(f).name for f, _ in s.skipped) == ["empty.tfrecord", "nolidar.tfrecord"]
    assert len(s.prepared) == 1


def test_bad_paths(tmp_path, tiny_segments, small_cfg):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConquerError, match="no .tfrecord files"):
        prepare(empty, tmp_path / "c", "train", small_cfg)
    with pytest.raises(ConquerError, match="input not found"):
        prepare(tmp_path / "missing", tmp_path / "c", "train", small_cfg)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConquerError, match="cannot write to output folder"):
        prepare(tiny_segments[0], blocker, "train", small_cfg)
    with pytest.raises(ConquerError, match="--split"):
        prepare(tiny_segments[0], tmp_path / "c", "dev", small_cfg)


def test_all_corrupt_is_an_error(tmp_path, small_cfg):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "a.tfrecord").write_bytes(encode_record(b"garbage"))
    with pytest.raises(ConquerError, match="all 1 skipped"):
        prepare(raw, tmp_path / "c", "train", small_cfg, skip_corrupt=True)


def test_killed_run_resumes(tmp_path, tiny_segments):
    """SIGKILL in the middle of a run: no partial shard is visible, and a re-run completes it."""
    raw = _raw(tmp_path, tiny_segments)
    out = tmp_path / "cache"
    cmd = [sys.executable, "-m", "conquer_cli", "--quiet", "prepare", str(raw), str(out), "--split", "train",
           "--config", str(REPO / "configs" / "voxel_detr_tiny.toml"), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True)
    manifest = out / "train" / "_manifest.json"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and json.loads(manifest.read_text())["shards"]:
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = json.loads(manifest.read_text())["shards"]
    assert 1 <= len(done) <= 3
    # Every listed shard is there, and no half-written file carries a final name: a shard the
    # kill caught between its rename and the manifest's update is whole (and redone on resume).
    shards = {p.name: p for p in (out / "train").glob("*.parquet")}
    assert {s["file"] for s in done.values()} <= set(shards)
    for name, path in shards.items():
        assert pq.read_metadata(path).num_rows > 0, name
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    cache = CacheSplit(out / "train")
    assert len(cache) == 9 and _no_temps(out)


def test_a_read_leaves_out_the_points_or_the_voxels(tmp_path, tiny_segments, small_cfg):
    """Each consumer reads the points or the voxels; the frame has the other as None, the rest equal."""
    prepare(_raw(tmp_path, tiny_segments), tmp_path / "cache", "train", small_cfg, workers=1)
    cache = CacheSplit(tmp_path / "cache" / "train")
    whole = cache.read_frame(1)
    no_voxels, no_points = cache.read_frame(1, voxels=False), cache.read_frame(1, points=False)
    assert no_voxels.voxel_coords is None and no_voxels.voxel_features is None and no_voxels.voxel_num_points is None
    assert no_points.points is None and no_points.point_nlz is None
    np.testing.assert_array_equal(no_voxels.points, whole.points)
    np.testing.assert_array_equal(no_voxels.point_nlz, whole.point_nlz)
    np.testing.assert_array_equal(no_points.voxel_features, whole.voxel_features)
    np.testing.assert_array_equal(no_points.voxel_coords, whole.voxel_coords)
    for part in (no_voxels, no_points):
        assert part.frame_id == whole.frame_id and part.labels.keys() == whole.labels.keys()
        np.testing.assert_array_equal(part.labels["boxes"], whole.labels["boxes"])
        np.testing.assert_array_equal(part.pose, whole.pose)
