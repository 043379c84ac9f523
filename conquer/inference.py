"""A checkpoint's predictions: model outputs -> the prediction table (``frame_id``, box columns, ``score``, ``label``).

``conquer predict`` keeps per frame the union of the ``predict.top_n`` best (query, class)
pairs and every pair scoring at least ``predict.score_floor``, and records both in the
file's metadata, so that eval's top-N and score-threshold selections come from one file
(:mod:`conquer.eval.selection` says which selections it serves exactly). A checkpoint's
file also records the checkpoint, its step and config hash, which eval carries into its metrics.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pyarrow as pa
import torch

from conquer.box_table import (
    ORIGIN_META,
    PREDICT_META,
    PredictionOrigin,
    PredictionSource,
    box_columns,
    write_parquet_atomic,
)
from conquer.device import resolve_device

if TYPE_CHECKING:
    from conquer.config import Config
    from conquer.eval.selection import Selection
    from conquer.models.detector import ConQueR


def keep_mask(scores: torch.Tensor, top_n: int, score_floor: float) -> torch.Tensor:
    """One frame's pairs to keep: the ``top_n`` best by score and every one scoring >= ``score_floor``."""
    rank = torch.empty_like(scores, dtype=torch.long)
    rank[torch.argsort(scores, descending=True, stable=True)] = torch.arange(len(scores), device=scores.device)
    return (rank < top_n) | (scores >= score_floor)


def predictions_table(frame_ids: list[str], preds: list[dict[str, torch.Tensor]],
                      source: PredictionSource | None = None, origin: PredictionOrigin | None = None) -> pa.Table:
    """Per-frame ``model.predict`` outputs -> one prediction table (WOD type codes as labels);
    ``source`` (what was kept per frame) and ``origin`` (the checkpoint) go into the file's metadata."""
    counts = [len(p["scores"]) for p in preds]
    boxes = np.concatenate([p["boxes"].detach().cpu().numpy() for p in preds]) if preds else np.zeros((0, 7))
    scores = np.concatenate([p["scores"].detach().cpu().numpy() for p in preds]) if preds else np.zeros(0)
    labels = np.concatenate([p["labels"].detach().cpu().numpy() for p in preds]) if preds else np.zeros(0)
    table = pa.table(
        {
            "frame_id": pa.array(np.repeat(np.asarray(frame_ids, dtype=object), counts).tolist(), pa.string()),
            **box_columns(boxes.astype(np.float32)),
            "score": pa.array(scores.astype(np.float32)),
            "label": pa.array(labels.astype(np.int8)),
        }
    )
    meta = dict(table.schema.metadata or {})
    if source is not None:
        meta[PREDICT_META] = source.to_json()
    if origin is not None:
        meta[ORIGIN_META] = origin.to_json()
    return table.replace_schema_metadata(meta)


def write_predictions(table: pa.Table, path: str | Path) -> Path:
    """Write a prediction table atomically (temp file + rename)."""
    path = Path(path)
    write_parquet_atomic(table, path)
    return path


@torch.no_grad()
def predict_split(model, cfg, split_dir: str | Path, out: str | Path, device: torch.device | str = "cpu",
                  batch_size: int | None = None, top_n: int | None = None, score_floor: float | None = None,
                  workers: int = 0, on_progress=None, origin: PredictionOrigin | None = None,
                  frames: Sequence[int] | None = None) -> Path:
    """Predict every frame of a prepared split (labels not needed) into a prediction parquet.

    Per frame the union of the ``top_n`` best (query, class) pairs by score (Voxel-DETR's
    top 300) and every pair scoring >= ``score_floor`` (ConQueR's 0.1) is kept; the
    defaults are ``cfg.predict``'s. ``conquer eval`` then applies its selection.
    ``origin`` (the checkpoint, if any) is recorded in the file's metadata. ``frames``
    (indices into the split, in the order to predict them) limits it to those frames.
    """
    from torch.utils.data import DataLoader, Subset

    from conquer.data.dataset import CacheDataset, collate

    p = cfg.predict
    batch_size = p.batch_size if batch_size is None else batch_size
    top_n = p.top_n if top_n is None else top_n
    score_floor = p.score_floor if score_floor is None else score_floor
    top_n, score_floor = p.held(top_n, score_floor)
    # Every (query, class) pair: the floor must see them all, not a top-N first.
    all_pairs = cfg.model.transformer.num_queries * cfg.model.num_classes
    dataset = CacheDataset(split_dir, cfg.voxel, cfg.model.max_voxels_eval, cap_rule=cfg.model.voxel_cap_rule)
    if frames is not None:
        dataset = Subset(dataset, list(frames))
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers,
                        collate_fn=partial(collate, coder=model.coder))
    was_training = model.training
    model.eval()
    frame_ids: list[str] = []
    preds: list[dict] = []
    pairs = 0
    done = 0
    for batch in loader:
        batch["voxel_coords"] = batch["voxel_coords"].to(device)
        batch["voxel_features"] = batch["voxel_features"].to(device)
        for pred in model.predict(batch, max_detections=all_pairs):
            pairs = max(pairs, len(pred["scores"]))
            keep = keep_mask(pred["scores"], top_n, score_floor)
            preds.append({k: v[keep].cpu() for k, v in pred.items()})
        frame_ids += batch["frame_ids"]
        done += len(batch["frame_ids"])
        if on_progress:
            on_progress(done, len(dataset))
    model.train(was_training)
    source = PredictionSource(top_n=top_n, score_floor=float(score_floor), pairs_per_frame=pairs or all_pairs)
    return write_predictions(predictions_table(frame_ids, preds, source, origin), out)


class LoadedModel(NamedTuple):
    """A checkpoint's model (in eval mode, on ``device``), its config, the checkpoint's state dict and path."""

    model: ConQueR
    config: Config
    state: dict
    device: torch.device
    checkpoint: Path | None = None

    def origin(self) -> PredictionOrigin | None:
        """What a prediction file records of the checkpoint (None without its path)."""
        if self.checkpoint is None:
            return None
        return PredictionOrigin(str(self.checkpoint), self.state.get("step"), self.config.digest())


def load_model(checkpoint: str | Path, device: str) -> LoadedModel:
    """The model of a ``conquer train`` checkpoint on the device named ``device`` (auto, cpu or cuda)."""
    from conquer.checkpoint import load_checkpoint
    from conquer.config import config_from_dict
    from conquer.models.detector import ConQueR
    from conquer.ops.sparse_backend import BACKEND

    dev = resolve_device(device)
    BACKEND.check_device(dev)
    state = load_checkpoint(checkpoint, map_location=dev)
    cfg = config_from_dict(state["config"])
    model = ConQueR(cfg).to(dev)
    model.load_state_dict(state["model"])
    model.eval()
    return LoadedModel(model, cfg, state, dev, Path(checkpoint))


def predict_checkpoint(loaded: LoadedModel, split_dir: str | Path, out: str | Path, batch_size: int | None = None,
                       top_n: int | None = None, score_floor: float | None = None, serve: Selection | None = None,
                       on_progress: Callable[[int, int], None] | None = None) -> Path:
    """Predict a prepared split with a loaded checkpoint into ``out`` (see :func:`predict_split`).

    Unset values come from the checkpoint config's ``predict`` section; ``serve``: an eval
    selection the file must serve exactly, which may enlarge what is kept (eval --checkpoint,
    :func:`conquer.eval.selection.covering_source`).
    """
    from conquer.eval.selection import covering_source

    cfg = loaded.config
    top_n = cfg.predict.top_n if top_n is None else top_n
    score_floor = cfg.predict.score_floor if score_floor is None else score_floor
    if serve is not None:
        top_n, score_floor = covering_source(serve, top_n, score_floor)
    # predict_split opens the split first (refusing another voxel config before any work).
    return predict_split(loaded.model, cfg, split_dir, out, loaded.device, batch_size=batch_size, top_n=top_n,
                         score_floor=score_floor, on_progress=on_progress, origin=loaded.origin())
