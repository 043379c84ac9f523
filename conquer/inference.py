"""Model outputs -> issue 3's prediction table (``frame_id``, box columns, ``score``, ``label``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from conquer.eval.evaluate import BOX_COLUMNS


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)
    return path
