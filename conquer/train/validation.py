"""Validation during training: predict the --val split, evaluate it as ``conquer eval`` does."""

from __future__ import annotations

import copy
from collections.abc import Iterable
from pathlib import Path

import torch

from conquer.config import Config
from conquer.models.voxel_detr import VoxelDETR
from conquer.train.batch import to_device
from conquer.train.precise_bn import update_bn_stats


def validate_split(model: VoxelDETR, cfg: Config, val: Path, out_dir: Path, device: torch.device, step: int) -> dict:
    """Predict ``val`` with ``model`` into ``out_dir`` and evaluate; returns L1/L2 mAP/mAPH at ``step``."""
    from conquer.eval.evaluate import EvalConfig, run_eval
    from conquer.eval.selection import covering_source
    from conquer.inference import predict_split

    pred_path = out_dir / "predictions.parquet"
    selection = EvalConfig()
    # What the file keeps must serve the validation's selection (as eval --checkpoint).
    top_n, floor = covering_source(selection, cfg.predict.top_n, cfg.predict.score_floor)
    predict_split(model, cfg, val, pred_path, device, batch_size=cfg.train.batch_size, top_n=top_n, score_floor=floor)
    result = run_eval(pred_path, out_dir, selection, cache=val, meta={"checkpoint_step": step})
    m = next(iter(result.variants.values()))
    return {"step": step, **{f"{lv}/{k}": m[lv][k] for lv in ("LEVEL_1", "LEVEL_2") for k in ("mAP", "mAPH")}}


def precise_bn_copy(model: VoxelDETR, batches: Iterable[dict], device: torch.device) -> VoxelDETR:
    """A copy of ``model`` whose BatchNorm statistics are re-estimated on ``batches`` (the
    model itself is untouched, so a training run's state, and its resume, stay exact)."""
    out = copy.deepcopy(model)
    update_bn_stats(out, batches, forward=lambda m, b: m(to_device(b, device)))
    return out
