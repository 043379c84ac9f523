"""Overfit one prepared frame: the convergence check of a model config.

A fixed number of optimiser steps on a single frame (the training config's AdamW +
OneCycle recipe, with the schedule's peak lr and warm-up set for a short run), then the
WOD metric on that same frame. Used by the overfit test and by benchmarks that compare
loss settings; single-threaded so the arithmetic is the same on any machine.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from conquer.config import Config
from conquer.data.dataset import CacheDataset, collate
from conquer.eval.evaluate import run_eval
from conquer.eval.selection import EvalConfig, Selection
from conquer.inference import predictions_table, write_predictions
from conquer.losses.criterion import build_criterion
from conquer.models.detector import ConQueR
from conquer.train.optim import build_optimizer, build_scheduler
from conquer.train.precise_bn import update_bn_stats


def overfit_one_frame(cfg: Config, split_dir: str | Path, out_dir: str | Path, steps: int = 300, lr: float = 3e-4,
                      pct_start: float = 0.1, seed: int = 0, min_gt: int = 10) -> dict:
    """Train ``steps`` steps on frame 0 of ``split_dir``, evaluate on it (every prediction,
    no score threshold: the WOD metric has none); returns the eval metrics (LEVEL_1 /
    LEVEL_2 blocks) plus ``"num_gt"`` and ``"last_losses"`` (the last step's loss terms). The
    criterion is the one training builds from the config (Query Contrast's terms included)."""
    optim = dataclasses.replace(cfg.train.optim, lr=lr, pct_start=pct_start)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        model = ConQueR(cfg)
        criterion = build_criterion(cfg.model, model.coder)
        dataset = CacheDataset(split_dir, cfg.voxel, cfg.model.max_voxels_train,
                               cap_rule=cfg.model.voxel_cap_rule)
        batch = collate([dataset[0]], model.coder)
        num_gt = len(batch["targets"][0]["labels"])
        if num_gt < min_gt:
            raise ValueError(f"frame 0 has {num_gt} objects: too few to mean something (need {min_gt})")
        opt = build_optimizer(model, optim)
        sched = build_scheduler(opt, optim, steps)
        terms: dict = {}
        for _ in range(steps):
            result = criterion(model(batch), batch["targets"], num_gt)
            terms = result.terms
            opt.zero_grad()
            result.total.backward()
            opt.step()
            sched.step()
            model.update_ema()  # ConQueR's EMA decoder follows each step, as in training
        # The backbone's BN statistics (momentum 0.01) trail a short run: re-estimate them.
        update_bn_stats(model, [batch])
        model.eval()
        preds = model.predict(batch, max_detections=300)
    finally:
        torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    path = write_predictions(predictions_table(batch["frame_ids"], preds), out_dir / "pred.parquet")
    result = run_eval(path, out_dir / "eval", EvalConfig(Selection(score_threshold=0.0)), cache=split_dir)
    metrics = dict(next(iter(result.variants.values())))
    metrics["num_gt"] = num_gt
    metrics["last_losses"] = {k: float(v) for k, v in terms.items()}
    return metrics
