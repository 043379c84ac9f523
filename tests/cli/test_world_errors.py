"""Errors of the machine (a full disk, no permission) are one line naming the file and what to
do, exit 1, never "internal error"; what was finished is kept and a re-run resumes."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest

from conquer.data.cache import CacheSplit
from conquer.data.shard_writer import AtomicParquetWriter
from conquer_cli.app import main
from conquer_cli.world_errors import world_error

REPO = Path(__file__).resolve().parents[2]


def _main(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code


def test_world_errors_name_the_file_and_the_way_on():
    full = OSError(errno.ENOSPC, "No space left on device", "/data/cache/train/seg.parquet")
    assert world_error(full) == ("/data/cache/train/seg.parquet: no space left on the device; free some (or choose "
                                 "another output folder) and re-run: finished work is kept and resumes "
                                 "(No space left on device)")
    assert world_error(OSError(errno.EACCES, "Permission denied", "/x")).startswith("/x: permission denied")
    assert world_error(OSError(errno.ENOENT, "No such file", "/x")) is None  # not the machine's fault
    assert world_error(ValueError("a bug")) is None


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_prepare_on_a_full_disk_says_so_and_a_rerun_completes(tiny_segments, tmp_path, monkeypatch, capsys, code):
    first: list[str] = []
    real = AtomicParquetWriter.write

    def second_shard_fails(self, table):
        first[:] = first or [self.path.stem]
        if self.path.stem != first[0]:  # the first segment's files are written, the next one's fail
            raise OSError(code, errno.errorcode[code], str(self.tmp))
        return real(self, table)

    monkeypatch.setattr(AtomicParquetWriter, "write", second_shard_fails)
    argv = ["prepare", str(tiny_segments[0].parent), str(tmp_path / "cache"), "--split", "train", "--config",
            str(REPO / "configs" / "voxel_detr_tiny.toml"), "--workers", "1"]  # in this process: patched
    assert _main(argv) == 1
    err = capsys.readouterr().err
    assert "internal error" not in err and err.count("error:") == 1
    assert ("no space left on the device" if code == errno.ENOSPC else "permission denied") in err
    manifest = json.loads((tmp_path / "cache" / "train" / "_manifest.json").read_text())
    assert manifest["complete"] is False and len(manifest["shards"]) == 1  # the finished segment is kept
    assert not list((tmp_path / "cache").rglob("*.tmp"))
    monkeypatch.setattr(AtomicParquetWriter, "write", real)
    assert _main(argv) == 0
    assert len(CacheSplit(tmp_path / "cache" / "train")) == 9


def test_training_and_eval_on_a_full_disk_say_so(tiny_cache, tmp_path, monkeypatch, capsys):
    _, train = tiny_cache("train")
    _, val = tiny_cache("val")
    import torch

    real_save, saves = torch.save, []

    def full_after_first(obj, f, *a, **k):  # what torch's zip writer says on ENOSPC
        saves.append(f)
        if len(saves) > 1:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 5793408 vs 5793296")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr("conquer.checkpoint.torch.save", full_after_first)
    run = ["train", "--config", str(REPO / "configs" / "voxel_detr_tiny.toml"), "--cache", str(train), "--name", "r",
           "--runs", str(tmp_path / "runs"), "--max-steps", "3", "--threads", "1", "--workers", "0",
           "--set", "train.checkpoint_every=1"]
    assert _main(run) == 1
    err = capsys.readouterr().err
    assert "internal error" not in err and err.count("error:") == 1, err
    assert "could not write checkpoint" in err and "the previous last.pt is intact" in err
    last = tmp_path / "runs" / "r" / "checkpoints" / "last.pt"
    assert torch.load(last, weights_only=False)["step"] == 1  # the step-1 checkpoint, intact
    monkeypatch.undo()

    def no_space(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr("conquer.eval.variant_folder.write_json_atomic", no_space)
    assert _main(["eval", "--checkpoint", str(last), "--cache", str(val), "--out", str(tmp_path / "ev")]) == 1
    err = capsys.readouterr().err
    assert "internal error" not in err and "metrics.json: no space left on the device" in err
