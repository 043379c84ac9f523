"""Shards of one split prepared at the same time into one folder (a SLURM array over a shared
file system): every run gives the cache a sequential prepare gives, and a shard killed
mid-write leaves the others whole and is redone by its own re-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conquer.data.cache import CacheSplit
from conquer.data.completeness import completeness
from conquer.files import sha256_file, stale_temp, temp_path
from conquer.synth import PRESETS, synthesize

REPO = Path(__file__).resolve().parents[2]
SHARDS = 4


@pytest.fixture(scope="module")
def eight_segments(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eight_raw")
    synthesize(out, segments=8, frames=2, preset=PRESETS["tiny"], seed=21)
    return out


def _cmd(raw: Path, out: Path, shard: str | None) -> list[str]:
    return [sys.executable, "-m", "conquer_cli", "--quiet", "prepare", str(raw), str(out), "--split", "train",
            "--config", str(REPO / "configs" / "voxel_detr_tiny.toml"), "--workers", "1",
            *(["--shard", shard] if shard else [])]


def _contents(split: Path) -> dict[str, str]:
    """Every frame file and GT-database file of the split, by name, with its sha256."""
    files = [*split.glob("*.parquet"), *(split / "_gt_database").glob("*.parquet")]
    return {str(p.relative_to(split)): sha256_file(p) for p in files}


def test_four_shards_at_once_give_the_sequential_cache_every_time(eight_segments, tmp_path):
    subprocess.run(_cmd(eight_segments, tmp_path / "seq", None), cwd=REPO, check=True)
    want = _contents(tmp_path / "seq" / "train")
    assert len(want) == 16
    for attempt in range(3):
        out = tmp_path / f"par{attempt}"
        procs = [subprocess.Popen(_cmd(eight_segments, out, f"{i}/{SHARDS}"), cwd=REPO, stderr=subprocess.PIPE,
                                  text=True) for i in range(SHARDS)]
        seen = _read_while_running(out / "train", procs)
        errors = [p.communicate(timeout=300)[1] for p in procs]
        assert seen, "the reader never saw a manifest while the shards ran"
        assert all(p.returncode == 0 for p in procs), errors
        split = out / "train"
        assert completeness(split).describe() == "complete (4 of 4 shards)", attempt
        assert _contents(split) == want, attempt
        assert len(CacheSplit(split)) == 16 and not list(split.rglob("*.tmp"))


def _read_while_running(split: Path, procs: list[subprocess.Popen]) -> set[str]:
    """A reader beside the running shards: every manifest parses and every listed shard reads
    whole (no torn file), its state "n of 4 shards prepared" until all are done. Returns the
    states it saw."""
    seen: set[str] = set()
    while any(p.poll() is None for p in procs):
        if list(split.glob("_manifest*.json")):
            seen.add(completeness(split).describe())
            for frame in CacheSplit(split).iter_frames():
                assert frame.frame_id
        time.sleep(0.01)
    return seen


def test_a_killed_shard_leaves_the_others_whole(eight_segments, tmp_path):
    out = tmp_path / "cache"
    slow = subprocess.Popen(_cmd(eight_segments, out, f"0/{SHARDS}"), cwd=REPO, start_new_session=True)
    others = [subprocess.Popen(_cmd(eight_segments, out, f"{i}/{SHARDS}"), cwd=REPO) for i in range(1, SHARDS)]
    # Killed while it writes a file of its own (a temp file named with its pid).
    deadline = time.time() + 120
    while time.time() < deadline and slow.poll() is None and not list(out.rglob(f".*.{slow.pid}.tmp")):
        time.sleep(0.005)
    assert slow.poll() is None, "shard 0 finished before it could be killed"
    os.killpg(slow.pid, signal.SIGKILL)
    slow.wait()
    assert all(p.wait(timeout=300) == 0 for p in others)
    state = completeness(out / "train").describe()
    assert "3 of 4 shards prepared" in state and "0/4" in state, state
    # The killed shard's re-run completes the split (its own leftovers are stale: its pid is gone).
    subprocess.run(_cmd(eight_segments, out, f"0/{SHARDS}"), cwd=REPO, check=True)
    assert completeness(out / "train").describe() == "complete (4 of 4 shards)"
    assert not list((out / "train").rglob("*.tmp"))


def test_only_dead_processes_temp_files_are_stale(tmp_path):
    mine = temp_path(tmp_path / "a.parquet")
    assert not stale_temp(mine)  # this process is alive
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    gone = mine.with_name(mine.name.replace(f".{os.getpid()}.tmp", f".{dead.pid}.tmp"))
    assert stale_temp(gone)
    assert not stale_temp(tmp_path / ".a.parquet.@another-host.1.tmp")  # another host's: never
    assert stale_temp(tmp_path / f".a.parquet.{dead.pid}.tmp")  # an earlier version's name: this host's
    assert not stale_temp(tmp_path / "a.parquet")
