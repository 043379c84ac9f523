"""The tiny Voxel-DETR overfits one synthetic scene (issue 4's convergence check).

300 optimiser steps on one prepared demo-preset frame, then issue 3's evaluator on that
frame: WOD LEVEL_2 mAP >= 0.9. The recipe is the training config's (AdamW + OneCycle,
the released code's betas / weight decay / momentum cycle) with the tiny config's
loss settings; only the length of the schedule, its peak lr and warm-up fraction are
set here, for a 300-step run on a single frame.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from conquer.config import load_config
from conquer.data.dataset import CacheDataset, collate
from conquer.data.prepare import prepare
from conquer.eval.evaluate import EvalConfig, run_eval
from conquer.inference import predictions_table, write_predictions
from conquer.losses.detection import DetectionCriterion
from conquer.models.voxel_detr import VoxelDETR
from conquer.train.optim import build_optimizer, build_scheduler
from conquer.train.precise_bn import update_bn_stats
from conquer.wod.synth_presets import PRESETS
from conquer.wod.synthetic import synthesize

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
    optim = dataclasses.replace(cfg.train.optim, lr=3e-4, pct_start=0.1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same arithmetic whatever the machine's core count
    try:
        torch.manual_seed(0)
        model = VoxelDETR(cfg)
        criterion = DetectionCriterion(model.num_classes, cfg.model.loss, model.coder)
        dataset = CacheDataset(split_dir, cfg.voxel, cfg.model.max_voxels_train)
        batch = collate([dataset[0]], model.coder)
        num_gt = len(batch["targets"][0]["labels"])
        assert num_gt >= 10, "the scene must be crowded enough to mean something"
        opt = build_optimizer(model, optim)
        sched = build_scheduler(opt, optim, STEPS)
        for _ in range(STEPS):
            loss, _, _ = criterion(model(batch), batch["targets"], num_gt)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        # The backbone's BN statistics (momentum 0.01) trail a 300-step run: re-estimate them.
        update_bn_stats(model, [batch])
        model.eval()
        preds = model.predict(batch, max_detections=300)
    finally:
        torch.set_num_threads(threads)
    path = write_predictions(predictions_table(batch["frame_ids"], preds), tmp_path / "pred.parquet")
    # The WOD metric itself has no score threshold: evaluate every prediction.
    result = run_eval(path, tmp_path / "eval", EvalConfig(score_threshold=0.0), cache=split_dir)
    metrics = next(iter(result.variants.values()))
    level2 = metrics["LEVEL_2"]
    per_class = {k: level2[k] and round(level2[k]["AP"], 3) for k in ("Vehicle", "Pedestrian", "Cyclist")}
    print(json.dumps({"L2 mAP": level2["mAP"], **per_class}))
    assert level2["mAP"] >= 0.9, per_class
