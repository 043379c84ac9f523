"""Fault injection: every kind of file the project writes, truncated, bit-flipped and emptied,
read back by the command that uses it: one `error:` line naming the file, exit 1, never an
internal error, and nothing else changed."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from conquer_cli.app import main

REPO = Path(__file__).resolve().parents[2]
DAMAGE = ("truncated", "flipped", "emptied")


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "flipped":
        mid = len(data) // 2
        data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    else:
        data = bytearray()
    path.write_bytes(bytes(data))


def _main(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exc:
        main(["--quiet", *argv])
    return exc.value.code


@pytest.fixture(scope="module")
def world(tiny_cache, tmp_path_factory) -> Path:
    """A run of 2 steps, its eval (predictions, metrics.json) and the caches, made once."""
    root = tmp_path_factory.mktemp("world")
    _, train = tiny_cache("train")
    _, val = tiny_cache("val")
    shutil.copytree(train, root / "cache" / "train")
    shutil.copytree(val, root / "cache" / "val")
    with pytest.raises(SystemExit):
        main(["--quiet", "train", "--config", str(REPO / "configs" / "voxel_detr_tiny.toml"), "--cache",
              str(root / "cache" / "train"), "--name", "r", "--runs", str(root / "runs"), "--max-steps", "2",
              "--threads", "1", "--workers", "0"])
    with pytest.raises(SystemExit):
        main(["--quiet", "eval", "--checkpoint", str(root / "runs" / "r" / "checkpoints" / "last.pt"), "--cache",
              str(root / "cache" / "val"), "--out", str(root / "ev"), "--score-threshold", "0", "--top-n", "50"])
    return root


def _first(folder: Path, pattern: str) -> Path:
    return sorted(folder.glob(pattern))[0]


#: file kind -> (the file in the world, the command that reads it)
CASES = {
    # A read fails on the pages it reads (tests/data/test_integrity.py); --verify reads every byte.
    "cache shard": (lambda w: _first(w / "cache" / "val", "*.parquet"),
                    lambda w: ["info", str(w / "cache/val"), "--verify"]),
    "manifest": (lambda w: w / "cache/val/_manifest.json", lambda w: ["info", str(w / "cache/val")]),
    # (A one-step run pastes nothing: GT-Aug fades out over its last epoch.)
    "GT database": (lambda w: _first(w / "cache/train/_gt_database", "*.parquet"),
                    lambda w: ["info", str(w / "cache/train")]),
    "checkpoint": (lambda w: w / "runs/r/checkpoints/last.pt",
                   lambda w: ["predict", "--checkpoint", str(w / "runs/r/checkpoints/last.pt"), "--cache",
                              str(w / "cache/val"), "--out", str(w / "p.parquet")]),
    "run config.toml": (lambda w: w / "runs/r/config.toml",
                        lambda w: ["train", "--resume", "--name", "r", "--runs", str(w / "runs"), "--max-steps",
                                   "2"]),
    "run.json": (lambda w: w / "runs/r/run.json",
                 lambda w: ["train", "--resume", "--name", "r", "--runs", str(w / "runs"), "--max-steps", "2"]),
    "predictions": (lambda w: _first(w / "ev", "*/predictions.parquet"),
                    lambda w: ["eval", "--predictions", str(_first(w / "ev", "*/predictions.parquet")), "--cache",
                               str(w / "cache/val"), "--out", str(w / "ev3"), "--overwrite", "--score-threshold",
                               "0"]),
    "metrics.json": (lambda w: _first(w / "ev", "*/metrics.json"),
                     lambda w: ["report", str(w / "ev"), "--out", str(w / "rep")]),
}


def _tree(root: Path, skip: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*")
            if p.is_file() and p != skip and "ev2" not in p.parts and "ev3" not in p.parts}


@pytest.mark.parametrize("kind", list(CASES))
def test_each_command_reads_its_intact_file(world, tmp_path, kind):
    """The control: with the file intact, the same command succeeds."""
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    assert _main(CASES[kind][1](w)) == 0


@pytest.mark.parametrize("how", DAMAGE)
@pytest.mark.parametrize("kind", list(CASES))
def test_a_damaged_file_is_one_line_naming_it(world, tmp_path, capsys, kind, how):
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    target_of, command = CASES[kind]
    target = target_of(w)
    _damage(target, how)
    before = _tree(w, target)
    capsys.readouterr()
    code = _main(command(w))
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert code == 1 and len(errors) == 1, (kind, how, err)
    assert "internal error" not in err and "Traceback" not in err, (kind, how, err)
    assert target.name in err, (kind, how, err)
    assert "not in the ground truth" not in err, (kind, how, err)  # damage named as damage, not as other data
    # Nothing the command found intact was changed by its failure.
    assert {k: v for k, v in _tree(w, target).items() if k in before} == before, (kind, how)
