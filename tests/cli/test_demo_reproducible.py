"""The demo's trainings are reproducible bit for bit: its two train stages, as the pipeline
writes them (threads, loader, seed, epochs), started twice side by side on a small cache,
give identical weights, optimiser state and logged losses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from conquer.checkpoint import load_checkpoint
from tests.support.pipelines import load_pipeline

REPO = Path(__file__).resolve().parents[2]
STEPS = 3


def _demo_argv(stage: str, cache: Path, val: Path, runs: Path) -> list[str]:
    """The demo's train stage's command line on other data, cut to a few steps."""
    _, stages = load_pipeline(REPO / "pipelines" / "demo.toml")
    argv = list(next(s for s in stages if s.name == stage).argv)
    for opt, value in (("--cache", cache), ("--val", val), ("--runs", runs)):
        argv[argv.index(opt) + 1] = str(value)
    return [*argv, "--max-steps", str(STEPS)]


def _losses(run: Path) -> list[float]:
    return [r["loss"] for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if "loss" in r]


def _same(a, b, where: str) -> None:
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_the_demo_trainings_are_bitwise_reproducible(tiny_cache, tmp_path):
    _, train = tiny_cache("train")
    _, val = tiny_cache("val")
    procs = []
    for copy in ("first", "second"):
        for stage in ("train_voxel_detr", "train_conquer"):  # the demo's two trainings, side by side
            argv = _demo_argv(stage, train, val, tmp_path / copy)
            procs.append(subprocess.Popen([sys.executable, "-m", "conquer_cli", *argv], cwd=REPO,
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    for p in procs:
        out = p.communicate(timeout=600)[0]
        assert p.returncode == 0, out
    for name in ("voxel_detr", "conquer"):
        a, b = (load_checkpoint(tmp_path / copy / name / "checkpoints" / "last.pt") for copy in ("first", "second"))
        assert a["step"] == b["step"] == STEPS and a["threads"] == 1
        for part in ("model", "optimizer", "scheduler", "rng"):
            _same(a[part], b[part], f"{name}.{part}")
        assert a["model"].keys() and _losses(tmp_path / "first" / name) == _losses(tmp_path / "second" / name)
        # The validation at the end (the demo's val on the last step) too.
        assert a["val_history"] == b["val_history"] and a["val_history"]
