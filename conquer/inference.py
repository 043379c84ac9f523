"""Model outputs -> issue 3's prediction table (``frame_id``, box columns, ``score``, ``label``)."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from conquer.eval.evaluate import BOX_COLUMNS, write_parquet_atomic


def predictions_table(frame_ids: list[str], preds: list[dict[str, torch.Tensor]]) -> pa.Table:
    """Per-frame ``model.predict`` outputs -> one prediction table (WOD type codes as labels)."""
    counts = [len(p["scores"]) for p in preds]
    boxes = np.concatenate([p["boxes"].detach().cpu().numpy() for p in preds]) if preds else np.zeros((0, 7))
    scores = np.concatenate([p["scores"].detach().cpu().numpy() for p in preds]) if preds else np.zeros(0)
    labels = np.concatenate([p["labels"].detach().cpu().numpy() for p in preds]) if preds else np.zeros(0)
    return pa.table(
        {
            "frame_id": pa.array(np.repeat(np.asarray(frame_ids, dtype=object), counts).tolist(), pa.string()),
            **{c: pa.array(boxes[:, i].astype(np.float32)) for i, c in enumerate(BOX_COLUMNS)},
            "score": pa.array(scores.astype(np.float32)),
            "label": pa.array(labels.astype(np.int8)),
        }
    )


def write_predictions(table: pa.Table, path: str | Path) -> Path:
    """Write a prediction table atomically (temp file + rename)."""
    path = Path(path)
    write_parquet_atomic(table, path)
    return path


@torch.no_grad()
def predict_split(model, cfg, split_dir: str | Path, out: str | Path, device: torch.device | str = "cpu",
                  batch_size: int = 4, max_per_frame: int = 300, workers: int = 0,
                  on_progress=None) -> Path:
    """Predict every frame of a prepared split (labels not needed) into a prediction parquet.

    Per frame the ``max_per_frame`` best (query, class) pairs by score are kept (the
    paper's Voxel-DETR keeps the top 300; ``conquer eval`` then applies its selection).
    """
    from torch.utils.data import DataLoader

    from conquer.data.dataset import CacheDataset, collate

    dataset = CacheDataset(split_dir, cfg.voxel, cfg.model.max_voxels_eval)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers,
                        collate_fn=partial(collate, coder=model.coder))
    was_training = model.training
    model.eval()
    frame_ids: list[str] = []
    preds: list[dict] = []
    done = 0
    for batch in loader:
        batch["voxel_coords"] = batch["voxel_coords"].to(device)
        batch["voxel_features"] = batch["voxel_features"].to(device)
        preds += [{k: v.cpu() for k, v in p.items()} for p in model.predict(batch, max_detections=max_per_frame)]
        frame_ids += batch["frame_ids"]
        done += len(batch["frame_ids"])
        if on_progress:
            on_progress(done, len(dataset))
    model.train(was_training)
    return write_predictions(predictions_table(frame_ids, preds), out)
