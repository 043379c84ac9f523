"""`prepare` from WOD v2: the same cache as from v1, resume keyed on the component files, bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conquer.data.layout import GT_DATABASE_DIR
from conquer.data.prepare import prepare
from conquer.errors import ConquerError, DataError
from conquer.wod import v2_schema as v2
from tests.wod.test_v2_reader import write_v2


@pytest.fixture(scope="module")
def roots(tiny_segments, tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("v1_v2")
    v1 = base / "v1"
    v1.mkdir()
    for s in tiny_segments:
        shutil.copy(s, v1 / s.name)
    write_v2(tiny_segments, base / "v2")
    return v1, base / "v2"


def _manifest(split_dir: Path) -> dict:
    return json.loads((split_dir / "_manifest.json").read_text())


def assert_same_cache(a: Path, b: Path) -> None:
    """Every shard and GT-database file of two split folders holds the same table."""
    for sub in ("", GT_DATABASE_DIR):
        names = sorted(p.name for p in (a / sub).glob("*.parquet"))
        assert names and names == sorted(p.name for p in (b / sub).glob("*.parquet"))
        for n in names:
            ta, tb = pq.read_table(a / sub / n), pq.read_table(b / sub / n)
            assert ta.schema.remove_metadata() == tb.schema.remove_metadata()
            assert ta.equals(tb), f"{sub}/{n} differs"
    ma, mb = _manifest(a), _manifest(b)
    assert {k: (e["frame_ids"], e["frames"], e["gt_objects"]) for k, e in ma["shards"].items()} == {
        k: (e["frame_ids"], e["frames"], e["gt_objects"]) for k, e in mb["shards"].items()}


@pytest.mark.parametrize("split", ["train", "test"])
def test_v2_gives_the_v1_cache(roots, tmp_path, small_cfg, split):
    v1, v2_root = roots
    prepare(v1, tmp_path / "from_v1", split, small_cfg)
    summary = prepare(v2_root, tmp_path / "from_v2", split, small_cfg, workers=2)
    assert summary.frames == 9 and len(summary.prepared) == 3
    if split == "train":
        assert_same_cache(tmp_path / "from_v1" / split, tmp_path / "from_v2" / split)
    else:  # test: no labels, so no lidar_box is read
        for p in (tmp_path / "from_v1" / split).glob("*.parquet"):
            assert pq.read_table(p).equals(pq.read_table(tmp_path / "from_v2" / split / p.name))
    entry = next(iter(_manifest(tmp_path / "from_v2" / split)["shards"].values()))
    assert entry["source_format"] == "v2" and entry["source"] == entry["segment"]
    components = {v2.LIDAR, v2.LIDAR_POSE, v2.CALIBRATION, v2.VEHICLE_POSE} | ({v2.BOX} if split == "train" else set())
    assert set(entry["source_files"]) == components
    lidar = v2_root / "lidar" / f"{entry['segment']}.parquet"
    assert entry["source_files"]["lidar"]["size"] == lidar.stat().st_size
    assert len(entry["source_files"]["lidar"]["sha256"]) == 64


def test_resume_is_keyed_on_the_component_files(roots, tmp_path, small_cfg):
    _, v2_root = roots
    root = tmp_path / "v2"
    shutil.copytree(v2_root, root)
    prepare(root, tmp_path / "cache", "train", small_cfg)
    again = prepare(root, tmp_path / "cache", "train", small_cfg)
    assert len(again.resumed) == 3 and not again.prepared
    # Another content of one component file (same size even) re-prepares that segment only.
    manifest_path = tmp_path / "cache" / "train" / "_manifest.json"
    manifest = json.loads(manifest_path.read_text())
    name = sorted(manifest["shards"])[0]
    manifest["shards"][name]["source_files"]["lidar_box"]["sha256"] = "0" * 64
    manifest_path.write_text(json.dumps(manifest))
    third = prepare(root, tmp_path / "cache", "train", small_cfg)
    assert third.prepared == [name] and len(third.resumed) == 2
    poses = pq.read_table(root / v2.VEHICLE_POSE / f"{name}.parquet")
    pq.write_table(poses, root / v2.VEHICLE_POSE / f"{name}.parquet", compression="zstd")  # other bytes
    assert prepare(root, tmp_path / "cache", "train", small_cfg).prepared == [name]


def test_a_bad_segment_is_skipped_alone(roots, tmp_path, small_cfg):
    _, v2_root = roots
    root = tmp_path / "v2"
    shutil.copytree(v2_root, root)
    bad = sorted((root / v2.LIDAR).glob("*.parquet"))[1]
    (root / v2.LIDAR_POSE / bad.name).unlink()
    with pytest.raises(DataError, match=f"{bad.stem} has no lidar_pose component file"):
        prepare(root, tmp_path / "stop", "train", small_cfg)
    stopped = tmp_path / "stop" / "train"
    assert not (stopped / bad.name).exists() and not list(stopped.rglob("*.tmp"))  # nothing partial
    summary = prepare(root, tmp_path / "cache", "train", small_cfg, skip_corrupt=True)
    assert len(summary.prepared) == 2 and len(summary.skipped) == 1
    where, reason = summary.skipped[0]
    assert f"v2 segment {bad.stem}" in where and "lidar_pose" in reason
    bad.write_bytes(bad.read_bytes()[:100])  # truncated lidar file
    (root / v2.LIDAR_POSE / bad.name).write_bytes(b"")
    summary = prepare(root, tmp_path / "cache2", "train", small_cfg, skip_corrupt=True)
    assert len(summary.prepared) == 2 and "not a readable parquet file" in summary.skipped[0][1]


def test_format_detection(roots, tmp_path, small_cfg):
    v1, v2_root = roots
    with pytest.raises(ConquerError, match="no .tfrecord files in .*: it is a WOD v2 root"):
        prepare(v2_root, tmp_path / "c", "train", small_cfg, source_format="v1")
    with pytest.raises(DataError, match="without the component folder"):  # --format v2 on a v1 folder
        prepare(v1, tmp_path / "c", "train", small_cfg, source_format="v2")
    both = tmp_path / "both"
    shutil.copytree(v2_root, both)
    shutil.copy(next(v1.glob("*.tfrecord")), both)
    with pytest.raises(ConquerError, match="both WOD v1 .tfrecord files and WOD v2 component folders"):
        prepare(both, tmp_path / "c", "train", small_cfg)
    assert len(prepare(both, tmp_path / "c", "train", small_cfg, source_format="v2").prepared) == 3
