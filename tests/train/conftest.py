"""The training tests' tiny config and caches (one per test module)."""

from __future__ import annotations

from pathlib import Path

import pytest

from conquer.config import load_config, replace_train
from conquer.data.prepare import prepare

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_cfg():
    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    return replace_train(cfg, batch_size=2, workers=0, log_every=1, checkpoint_every=2, eval_every_epochs=0)


@pytest.fixture(scope="module")
def caches(tiny_segments, tiny_cfg, tmp_path_factory):
    root = tmp_path_factory.mktemp("train_cache")
    prepare(tiny_segments[0].parent, root, split="train", cfg=tiny_cfg)
    prepare(tiny_segments[0].parent, root, split="val", cfg=tiny_cfg)
    return root / "train", root / "val"
