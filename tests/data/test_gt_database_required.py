"""GT-Aug is part of the recipe: a train split without a usable GT database is refused (two
ways on named), and a damaged GT-database file is one line naming it, never an internal error."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conquer.data.gt_database import GTDatabaseError, gt_schema, require_gt_database
from conquer.data.layout import GT_DATABASE_DIR

REPO = Path(__file__).resolve().parents[2]
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


def _train(split: Path, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "conquer_cli", "train", "--config", "voxel_detr_tiny", "--cache",
                           str(split), "--name", "t", "--runs", str(tmp_path / "runs"), "--max-steps", "1",
                           "--threads", "1", "--workers", "0", *extra], cwd=REPO, capture_output=True, text=True)


def test_an_intact_database_counts_its_objects(split):
    assert require_gt_database(split, CLASSES) > 0


def test_a_missing_database_is_refused_with_both_ways_on(split, tmp_path):
    shutil.rmtree(split / GT_DATABASE_DIR)
    with pytest.raises(GTDatabaseError, match="has no GT database") as exc:
        require_gt_database(split, CLASSES)
    assert "conquer prepare" in str(exc.value) and "train.augment.gt_aug=false" in str(exc.value)
    out = _train(split, tmp_path)
    assert out.returncode == 1
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "has no GT database" in errors[0] and "internal error" not in out.stderr
    assert not (tmp_path / "runs" / "t" / "checkpoints").exists()  # refused before any step
    # The second way on works.
    assert _train(split, tmp_path, "--set", "train.augment.gt_aug=false").returncode == 0


def test_a_truncated_database_file_is_named(split, tmp_path):
    f = sorted((split / GT_DATABASE_DIR).glob("*.parquet"))[0]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(GTDatabaseError, match=f"GT database file {f} is damaged or truncated"):
        require_gt_database(split, CLASSES)
    out = _train(split, tmp_path)
    assert out.returncode == 1 and "internal error" not in out.stderr
    assert f"GT database file {f} is damaged" in out.stderr


def test_a_database_without_the_sampled_classes_is_refused(split):
    for f in (split / GT_DATABASE_DIR).glob("*.parquet"):  # every file intact, and empty
        pq.write_table(gt_schema().empty_table(), f)
    with pytest.raises(GTDatabaseError, match="holds no Vehicle, Pedestrian, Cyclist objects"):
        require_gt_database(split, CLASSES)
