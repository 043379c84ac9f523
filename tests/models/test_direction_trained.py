"""A points direction head trained on the generator's own ``fronts`` scenes tells a box from
the box turned by pi, for every class.

The "points" head reads the input voxels and its gradient trains only itself, so training it
alone on the GT term of the model's loss (each GT box shown at a random heading, the target
its own heading's candidate) is the head a checkpoint gets from that term. Slow (~30 s).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conquer.classes import CLASS_NAMES
from conquer.config import load_config
from conquer.data.dataset import CacheDataset, collate
from conquer.data.prepare import prepare
from conquer.models.direction_points import BoxPointsHeading, frame_voxels
from conquer.ops.box_coder import BoxCoder, best_heading, heading_bin, wrap_angle
from conquer.synth import PRESETS, synthesize

REPO = Path(__file__).resolve().parents[2]
STEPS = 300


def _gt_batch(ds: CacheDataset, idx, coder: BoxCoder, epoch: int | None = None):
    """Voxels [B, V, 5] (+ valid), GT boxes [B, M, 7] and labels [B, M] (-1: padding)."""
    batch = collate([ds[(i, epoch)] if epoch is not None else ds[i] for i in idx], coder)
    voxels, valid = frame_voxels(batch, torch.float32)
    m = max(len(t["labels"]) for t in batch["targets"])
    boxes, labels = torch.zeros(len(idx), max(m, 1), 7), torch.full((len(idx), max(m, 1)), -1)
    for i, t in enumerate(batch["targets"]):
        boxes[i, : len(t["labels"])], labels[i, : len(t["labels"])] = t["boxes"].float(), t["labels"]
    return voxels, valid, boxes, labels


def _picked(head, voxels, valid, boxes, labels, turn: torch.Tensor) -> torch.Tensor:
    """The heading the head picks for each box shown turned by ``turn`` [B, M]."""
    shown = boxes.clone()
    shown[..., 6] = boxes[..., 6] + turn
    classes = torch.nn.functional.one_hot(labels.clamp(min=0), len(CLASS_NAMES)).float()
    return best_heading(shown[..., 6], head(voxels, valid, shown, classes))


@pytest.fixture(scope="module")
def fronts(tmp_path_factory):
    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    raw, root = tmp_path_factory.mktemp("fronts_raw"), tmp_path_factory.mktemp("fronts_cache")
    synthesize(raw / "train", segments=3, frames=4, preset=PRESETS["fronts"], seed=21)
    synthesize(raw / "val", segments=2, frames=2, preset=PRESETS["fronts"], seed=22)
    prepare(raw / "train", root, split="train", cfg=cfg)
    prepare(raw / "val", root, split="val", cfg=cfg)
    return cfg, root


def test_a_trained_points_head_tells_a_box_from_its_half_turn(fronts):
    cfg, root = fronts
    d, coder = cfg.model.direction, BoxCoder(cfg.voxel.point_cloud_range)
    train = CacheDataset(root / "train", cfg.voxel, cfg.model.max_voxels_train, augment=cfg.train.augment)
    val = CacheDataset(root / "val", cfg.voxel, cfg.model.max_voxels_eval)
    torch.manual_seed(0)
    head = BoxPointsHeading(len(CLASS_NAMES), d.bins, d.neighbours, d.hidden)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for step in range(STEPS):
        voxels, valid, boxes, labels = _gt_batch(train, rng.choice(len(train), 2, replace=False), coder, step)
        shown = boxes.clone()
        shown[..., 6] += (torch.rand(labels.shape) * 2 - 1) * math.pi
        classes = torch.nn.functional.one_hot(labels.clamp(min=0), len(CLASS_NAMES)).float()
        target = heading_bin(shown[..., 6], boxes[..., 6], d.bins)
        real = labels >= 0
        loss = torch.nn.functional.cross_entropy(head(voxels, valid, shown, classes)[real], target[real])
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.eval()
    right: dict[int, list[torch.Tensor]] = {k: [] for k in range(len(CLASS_NAMES))}
    with torch.no_grad():
        for i in range(len(val)):
            voxels, valid, boxes, labels = _gt_batch(val, [i], coder)
            for turn in (0.0, math.pi):  # the box as labelled, and turned by pi: both read as the GT
                picked = _picked(head, voxels, valid, boxes, labels, torch.full(labels.shape, turn))
                faces = wrap_angle(picked - boxes[..., 6]).cos() > 0
                for k in right:
                    right[k].append(faces[labels == k])
    acc = {CLASS_NAMES[k]: torch.cat(v).float().mean().item() for k, v in right.items()}
    counts = {CLASS_NAMES[k]: sum(len(x) for x in v) for k, v in right.items()}
    assert min(counts.values()) >= 10, counts
    # The head turns its scores with the box, so a box and its half turn get the same pick, and
    # both face the GT only where the pick reads the front from the points (untrained: ~0.5).
    assert min(acc.values()) >= 0.8, acc
