"""A prepared split folder is a parquet dataset of its frames; a cache of the old layout gets
the rebuild message."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conquer.data.cache import SCHEMA_VERSION, CacheSplit
from conquer.data.prepare import prepare
from conquer.errors import CacheMismatchError


@pytest.fixture
def split(tmp_path, tiny_cache):
    cfg, split_dir = tiny_cache("train")
    return cfg, split_dir


def test_the_split_folder_reads_as_a_parquet_dataset(split):
    cfg, split_dir = split
    table = pq.read_table(split_dir, columns=["frame_id", "voxel_coords"])  # docs/formats.md's one-liner
    assert table.num_rows == len(CacheSplit(split_dir)) == 9
    assert sorted(table.column("frame_id").to_pylist()) == sorted(CacheSplit(split_dir).frame_ids)
    assert (split_dir / "_manifest.json").exists() and (split_dir / "_gt_database").is_dir()


def _legacy(split_dir: Path, tmp_path: Path) -> Path:
    """The split as schema 1 laid it out: manifest.json and gt_database/ beside the shards."""
    old = tmp_path / "old" / "train"
    old.mkdir(parents=True)
    for shard in split_dir.glob("*.parquet"):
        (old / shard.name).write_bytes(shard.read_bytes())
    manifest = json.loads((split_dir / "_manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**manifest, "schema_version": 1}))
    (old / "gt_database").mkdir()
    return old


def test_an_old_layout_is_named_and_rebuilt_with_overwrite(split, tmp_path, tiny_segments):
    cfg, split_dir = split
    old = _legacy(split_dir, tmp_path)
    with pytest.raises(CacheMismatchError, match="prepared by an older conquer .* --overwrite"):
        CacheSplit(old)
    with pytest.raises(CacheMismatchError, match="add --overwrite to rebuild it"):
        prepare(tiny_segments[0].parent, old.parent, split="train", cfg=cfg)
    prepare(tiny_segments[0].parent, old.parent, split="train", cfg=cfg, overwrite=True)
    assert not (old / "manifest.json").exists() and not (old / "gt_database").exists()
    assert CacheSplit(old).manifest["schema_version"] == SCHEMA_VERSION and len(CacheSplit(old)) == 9
