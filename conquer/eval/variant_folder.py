"""A variant folder of ``conquer eval``: one selection's ``metrics.json``, ``pr.parquet``,
``predictions.parquet`` and ``segment_counts.parquet``, built and written."""

from __future__ import annotations

import json
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from conquer import __version__
from conquer.box_table import box_columns, write_parquet_atomic
from conquer.classes import CLASS_NAMES
from conquer.eval.average_precision import SCORE_CUTOFFS
from conquer.eval.loading import Boxes
from conquer.eval.outcomes import OUTCOMES
from conquer.eval.segment_counts import FILE_NAME as SEGMENT_COUNTS_FILE
from conquer.eval.segment_counts import SegmentCounts
from conquer.eval.selection import EvalConfig
from conquer.files import write_json_atomic

# What write_variant writes; metrics.json first, so a removal cut short leaves nothing that report reads.
VARIANT_FILES = ("metrics.json", "pr.parquet", "predictions.parquet", SEGMENT_COUNTS_FILE)


@dataclass
class PRCurve:
    """One class's precision / heading-weighted precision / recall at one level, float32 [n_cutoffs] each."""

    name: str
    level: int
    precision: np.ndarray
    precision_heading: np.ndarray
    recall: np.ndarray


@dataclass
class Outcomes:
    """Per selected prediction [N]: outcome (TP: matched / FP / duplicate_FP), matched GT id
    (None if unmatched) and best IoU to a GT of its class (float32)."""

    outcome: np.ndarray  # [N] int8 code (conquer.eval.outcomes)
    matched_gt_id: pa.Array  # [N] string, null where unmatched
    iou: np.ndarray

    def columns(self) -> dict[str, pa.Array]:
        outcome = pa.DictionaryArray.from_arrays(pa.array(self.outcome, pa.int8()), pa.array(OUTCOMES, pa.string()))
        return {"outcome": outcome.cast(pa.string()), "matched_gt_id": self.matched_gt_id, "iou": pa.array(self.iou)}


@dataclass
class VariantResult:
    """One selection's outputs: the metrics dict and the tables of its variant folder."""

    metrics: dict
    pr: pa.Table
    predictions: pa.Table  # the selected predictions with their outcomes
    segment_counts: SegmentCounts


def selection_meta(cfg: EvalConfig, meta: dict) -> dict:
    """metrics.json's ``meta``: the run's ``meta`` and the selection's settings."""
    return {
        **meta,
        "variant": cfg.selection.variant_name(),
        "selection": cfg.selection.to_dict(),
        "iou_thresholds": dict(zip(CLASS_NAMES, cfg.iou_thresholds)),
        "metrics_backend": cfg.metrics_backend,
        "conquer_version": __version__,
    }


def pr_table(curves: list[PRCurve]) -> pa.Table:
    """One row per (class, level, score cutoff) with its precision, heading precision and recall."""

    def values(name: str) -> pa.Array:
        return pa.array(np.concatenate([getattr(c, name) for c in curves]) if curves else [], pa.float32())

    return pa.table(
        {
            "class": pa.array([c.name for c in curves for _ in SCORE_CUTOFFS], pa.string()),
            "level": pa.array([c.level for c in curves for _ in SCORE_CUTOFFS], pa.int8()),
            "score_cutoff": pa.array(np.tile(SCORE_CUTOFFS, len(curves)), pa.float32()),
            "precision": values("precision"),
            "precision_heading": values("precision_heading"),
            "recall": values("recall"),
        }
    )


def selected_table(pred: Boxes, outcomes: Outcomes, frame_ids: list[str]) -> pa.Table:
    """The selected predictions as a prediction table, with their outcome columns."""
    # Frame codes into the frame list: a dictionary column, cast to plain strings in Arrow's kernels.
    frame_id = pa.DictionaryArray.from_arrays(pa.array(pred.frame, pa.int32()), pa.array(frame_ids, pa.string()))
    return pa.table(
        {
            "frame_id": frame_id.cast(pa.string()),
            **box_columns(pred.box),
            "score": pa.array(pred.score),
            "label": pa.array(pred.label.astype(np.int8)),
            **outcomes.columns(),
        }
    )


def write_variant(folder: Path, variant: VariantResult) -> None:
    """Write the variant folder's four files, each whole or not at all."""
    # metrics.json as it always was: insertion order, not sorted.
    write_json_atomic(folder / "metrics.json", variant.metrics, sort_keys=False)
    write_parquet_atomic(variant.pr, folder / "pr.parquet")
    write_parquet_atomic(variant.predictions, folder / "predictions.parquet")
    write_parquet_atomic(variant.segment_counts.to_table(), folder / SEGMENT_COUNTS_FILE)


def is_variant_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a metrics.json that ``conquer eval`` wrote for it (its variant is the folder's name)."""
    try:
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    meta = metrics.get("meta") if isinstance(metrics, dict) else None
    return (isinstance(meta, dict) and meta.get("variant") == folder.name
            and "LEVEL_2" in metrics and "sparsity" in metrics)


def remove_stale_variants(out_dir: Path, written: Collection[str]) -> tuple[list[str], list[str]]:
    """Remove the variant folders in ``out_dir`` that an earlier eval wrote and this one (``written``) did not,
    so ``conquer report`` does not mix in a selection this call left out: (removed, kept with other files).

    Only eval's own files go; a folder that also holds other files keeps them (and stays)."""
    removed: list[str] = []
    kept: list[str] = []
    if not out_dir.is_dir():
        return removed, kept
    for folder in sorted(p for p in out_dir.iterdir() if p.is_dir() and p.name not in written):
        if not is_variant_folder(folder):
            continue
        for name in VARIANT_FILES:
            (folder / name).unlink(missing_ok=True)
        if any(folder.iterdir()):
            kept.append(folder.name)
        else:
            folder.rmdir()
        removed.append(folder.name)
    return removed, kept


def stale_note(removed: list[str], kept: list[str]) -> str:
    """The one note line naming the removed variant folders."""
    names = ", ".join(f"{n}/ (other files kept)" if n in kept else f"{n}/" for n in removed)
    return f"removed variant folders of an earlier eval that this one did not write: {names}"
