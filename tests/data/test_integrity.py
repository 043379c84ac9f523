"""Bit rot in a prepared split is caught on read: cache shards and GT-database files carry
parquet page checksums and are read with their verification on; `conquer prepare` re-does a
damaged shard."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conquer.data.cache import CacheSplit
from conquer.data.gt_database import GTDatabaseError, read_gt_database
from conquer.data.layout import GT_DATABASE_DIR
from conquer.errors import DataError

REPO = Path(__file__).resolve().parents[2]


def _flip(path: Path, column: str) -> None:
    """Flip 64 bytes inside the first data page of ``column`` (not its header, not the footer)."""
    meta = pq.read_metadata(path)
    names = [meta.row_group(0).column(i).path_in_schema for i in range(meta.num_columns)]
    col = meta.row_group(0).column(next(i for i, n in enumerate(names) if n.startswith(column)))
    start = col.data_page_offset + (col.total_compressed_size // 2)
    data = bytearray(path.read_bytes())
    data[start:start + 64] = bytes(b ^ 0xFF for b in data[start:start + 64])
    path.write_bytes(bytes(data))


def test_every_file_is_written_with_page_checksums(split):
    for f in [*split.glob("*.parquet"), *(split / GT_DATABASE_DIR).glob("*.parquet")]:
        pq.read_table(f, page_checksum_verification=True)  # intact: reads
        # pyarrow verifies only pages that carry a CRC: a flipped byte must fail, not pass.
    shard = sorted(split.glob("*.parquet"))[0]
    _flip(shard, "points")
    with pytest.raises(OSError, match="(?i)crc|checksum|corrupt|deserial"):
        pq.read_table(shard, page_checksum_verification=True)


def test_a_flipped_shard_fails_the_read_naming_it_and_prepare_redoes_it(split, tiny_segments, tmp_path):
    shard = sorted(split.glob("*.parquet"))[0]
    _flip(shard, "points")
    cache = CacheSplit(split)
    with pytest.raises(DataError, match="cache shard is damaged.*re-run `conquer prepare`") as exc:
        for _ in cache.iter_frames():
            pass
    assert shard.name in str(exc.value)
    out = subprocess.run([sys.executable, "-m", "conquer_cli", "prepare", str(tiny_segments[0].parent),
                          str(split.parent), "--split", "train", "--config",
                          str(REPO / "configs" / "voxel_detr_tiny.toml")], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert len(list(CacheSplit(split).iter_frames())) == 9  # every frame reads again


def test_a_flipped_gt_database_file_is_named(split):
    f = sorted((split / GT_DATABASE_DIR).glob("*.parquet"))[0]
    _flip(f, "points")
    with pytest.raises(GTDatabaseError, match=f"GT database file {f} is damaged"):
        read_gt_database(split)


def _info_verify(split: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "conquer_cli", "info", str(split), "--verify"], cwd=REPO,
                          capture_output=True, text=True)


def test_info_verify_checks_every_file_against_the_manifest(split, tiny_segments):
    ok = _info_verify(split)
    assert ok.returncode == 0, ok.stderr
    assert "6 file(s) intact" in ok.stdout  # 3 shards + their 3 GT-database files
    gt = sorted((split / GT_DATABASE_DIR).glob("*.parquet"))[0]
    _flip(gt, "points")
    bad = _info_verify(split)
    assert bad.returncode == 1 and f"damaged      {gt}" in bad.stdout.replace("\n", "")
    assert "1 of 6 file(s) damaged" in bad.stderr and "internal error" not in bad.stderr
    # A GT-database file alone damaged: prepare re-does its segment.
    out = subprocess.run([sys.executable, "-m", "conquer_cli", "prepare", str(tiny_segments[0].parent),
                          str(split.parent), "--split", "train", "--config",
                          str(REPO / "configs" / "voxel_detr_tiny.toml")], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert _info_verify(split).returncode == 0
    read_gt_database(split)
