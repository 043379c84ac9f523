"""The tiny Voxel-DETR overfits one synthetic scene (the convergence check).

300 optimiser steps on one prepared demo-preset frame, then the WOD evaluator on that
frame: WOD LEVEL_2 mAP >= 0.9. The recipe is the training config's (AdamW + OneCycle,
the released code's betas / weight decay / momentum cycle) with the tiny config's
loss settings; only the length of the schedule, its peak lr and warm-up fraction are
set here, for a 300-step run on a single frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conquer.config import load_config
from conquer.data.prepare import prepare
from conquer.synth import PRESETS, synthesize
from conquer.train.overfit import overfit_one_frame

REPO = Path(__file__).resolve().parents[2]
STEPS = 300


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory):
    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    root = tmp_path_factory.mktemp("overfit")
    synthesize(root / "raw", segments=1, frames=1, preset=PRESETS["demo"], seed=1)
    prepare(root / "raw", root / "cache", split="val", cfg=cfg)
    return cfg, root / "cache" / "val"


def test_tiny_model_overfits_one_scene(one_scene, tmp_path):
    cfg, split_dir = one_scene
    metrics = overfit_one_frame(cfg, split_dir, tmp_path, steps=STEPS, lr=3e-4, pct_start=0.1)
    level2 = metrics["LEVEL_2"]
    per_class = {k: level2[k] and round(level2[k]["AP"], 3) for k in ("Vehicle", "Pedestrian", "Cyclist")}
    print(json.dumps({"L2 mAP": level2["mAP"], **per_class}))
    assert level2["mAP"] >= 0.9, per_class


@pytest.mark.parametrize("config, has_contrast", [("voxel_detr_tiny", False), ("conquer_tiny", True)])
def test_the_overfit_check_trains_the_configs_own_criterion(config, has_contrast, one_scene, tmp_path):
    """ConQueR's overfit check trains with Query Contrast's terms (the criterion training builds)."""
    _, split_dir = one_scene
    cfg = load_config(REPO / "configs" / f"{config}.toml")
    losses = overfit_one_frame(cfg, split_dir, tmp_path, steps=2)["last_losses"]
    assert "dec2/cls" in losses
    assert any(k.startswith("qc") for k in losses) == has_contrast, sorted(losses)
    assert any(k.startswith("dn") for k in losses) == has_contrast
