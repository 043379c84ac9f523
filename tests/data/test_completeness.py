"""A split prepared by some of its shards, or cut short, is not passed off as whole: `info`
says what is missing, train and eval refuse it unless --allow-partial, and segments skipped as
corrupt are listed in the manifest."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conquer.config import load_config
from conquer.data.completeness import completeness
from conquer.data.prepare import prepare
from conquer.errors import DataError

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "voxel_detr_tiny.toml"


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "conquer_cli", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=600)


def test_one_of_two_shards_is_partial_until_the_other_is_prepared(tiny_segments, tmp_path):
    cfg, raw, out = load_config(TINY), tiny_segments[0].parent, tmp_path / "cache"
    prepare(raw, out, "train", cfg, shard=(0, 2))
    split = out / "train"
    state = completeness(split)
    assert not state.whole and state.missing == ["1/2"]
    assert state.describe() == "1 of 2 shards prepared; missing: 1/2"
    info = _cli("info", str(split))
    assert info.returncode == 0 and "shards       1 of 2 shards prepared; missing: 1/2" in info.stdout
    refused = _cli("train", "--config", str(TINY), "--cache", str(split), "--name", "r", "--runs",
                   str(tmp_path / "runs"), "--max-steps", "1", "--workers", "0")
    assert refused.returncode == 1 and "is partial: 1 of 2 shards prepared; missing: 1/2" in refused.stderr
    assert "--allow-partial" in refused.stderr and not (tmp_path / "runs" / "r").exists()
    evaluated = _cli("eval", "--predictions", str(tmp_path / "none.parquet"), "--cache", str(split))
    assert evaluated.returncode == 1 and "is partial" in evaluated.stderr
    allowed = _cli("train", "--config", str(TINY), "--cache", str(split), "--name", "r", "--runs",
                   str(tmp_path / "runs"), "--max-steps", "1", "--workers", "0", "--allow-partial")
    assert allowed.returncode == 0, allowed.stderr
    prepare(raw, out, "train", cfg, shard=(1, 2))
    assert completeness(split).whole and completeness(split).describe() == "complete (2 of 2 shards)"


def test_a_run_cut_short_is_partial_and_skipped_segments_are_listed(tiny_segments, tmp_path):
    from tests.data.test_prepare import _corrupt_copy

    cfg, raw = load_config(TINY), tmp_path / "raw"
    raw.mkdir()
    shutil.copy(tiny_segments[0], raw)
    bad = raw / "segment-zz_bad_with_camera_labels.tfrecord"  # sorts after the good one
    _corrupt_copy(tiny_segments[1], bad, "truncate")
    with pytest.raises(DataError):
        prepare(raw, tmp_path / "cache", "train", cfg)
    split = tmp_path / "cache" / "train"
    assert completeness(split).unfinished == ["all"] and not completeness(split).whole
    prepare(raw, tmp_path / "cache", "train", cfg, skip_corrupt=True)
    state = completeness(split)
    assert state.whole and [Path(f).name for f, _ in state.skipped] == [bad.name]
    manifest = json.loads((split / "_manifest.json").read_text())
    assert manifest["complete"] is True and manifest["shard_plan"] is None
    info = _cli("info", str(split))
    assert f"skipped      {bad}" in info.stdout
