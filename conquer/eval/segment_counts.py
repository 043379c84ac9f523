"""Per-segment evaluation counts: the figures of any multiset of segments as a weighted sum.

WOD matching is per frame, so every count behind AP / APH (TP, FP, FN and heading-accuracy
sums at each score cutoff) and behind the sparsity figures (predictions, false positives,
duplicate false positives, frames) of a set of segments is the sum of the segments'
counts. ``conquer eval`` writes them per variant (``segment_counts.parquet``, one row per
segment and class); :func:`figures` turns weights over segments (1 each: the evaluated
set; bootstrap multiplicities: a resample) into mAP / mAPH and the sparsity figures
without matching anything again. Segments are the ``<segment>`` part of the frame ids
(frames within a segment are correlated, so they are resampled together).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from conquer.classes import CLASS_NAMES
from conquer.errors import DataError, first_line
from conquer.eval.average_precision import (  # not wod_metrics: scipy, and the CLI loads this at start
    LEVELS,
    SCORE_CUTOFFS,
    ClassCounts,
    average_precision,
    mean_present,
    precision_recall,
)
from conquer.eval.outcomes import DUPLICATE_FP, FP
from conquer.frame_id import split_frame_id

FILE_NAME = "segment_counts.parquet"
#: The figures :func:`figures` returns, by name.
FIGURES = ("mAP/L1", "mAPH/L1", "mAP/L2", "mAPH/L2", "predictions/scene", "FP/scene", "duplicate FP/scene")


def segment_of(frame_id: str) -> str:
    """The segment of a ``<segment>/<timestamp>`` frame id; any other id is its own segment."""
    try:
        return split_frame_id(frame_id)[0]
    except ValueError:
        return frame_id


def segment_groups(frame_ids: list[str]) -> tuple[np.ndarray, list[str]]:
    """Segment index of each frame [F] and the segment names, in order of first appearance."""
    names = [segment_of(f) for f in frame_ids]
    segments = list(dict.fromkeys(names))
    index = {s: i for i, s in enumerate(segments)}
    return np.fromiter((index[n] for n in names), np.int64, len(names)), segments


@dataclass
class SegmentCounts:
    """Counts of one evaluated selection by segment: S segments, K classes, C score cutoffs."""

    segments: list[str]
    frames: np.ndarray  # [S]
    predictions: np.ndarray  # [S, K]
    false_positives: np.ndarray  # [S, K]
    duplicate_false_positives: np.ndarray  # [S, K]
    num_gt: dict[int, np.ndarray]  # level -> [S, K]
    tp: np.ndarray  # [S, K, C]
    fp: np.ndarray  # [S, K, C]
    sum_ha: np.ndarray  # [S, K, C]
    fn: dict[int, np.ndarray]  # level -> [S, K, C]

    def to_table(self) -> pa.Table:
        """One row per (segment, class); per-cutoff counts as list columns."""
        S, K = self.predictions.shape
        seg = np.repeat(np.arange(S), K)
        cls = np.tile(np.arange(K), S)

        def lists(a: np.ndarray) -> pa.Array:
            return pa.array(list(a.reshape(S * K, -1)), pa.list_(pa.float64()))

        cols = {
            "segment": pa.array([self.segments[i] for i in seg], pa.string()),
            "class": pa.array([CLASS_NAMES[k] for k in cls], pa.string()),
            "frames": pa.array(self.frames[seg], pa.int64()),
            "predictions": pa.array(self.predictions.reshape(-1), pa.int64()),
            "false_positives": pa.array(self.false_positives.reshape(-1), pa.int64()),
            "duplicate_false_positives": pa.array(self.duplicate_false_positives.reshape(-1), pa.int64()),
            **{f"num_gt_l{L}": pa.array(self.num_gt[L].reshape(-1), pa.int64()) for L in LEVELS},
            "tp": lists(self.tp), "fp": lists(self.fp), "sum_ha": lists(self.sum_ha),
            **{f"fn_l{L}": lists(self.fn[L]) for L in LEVELS},
        }
        meta = {b"conquer.score_cutoffs": ",".join(f"{c:.2f}" for c in SCORE_CUTOFFS).encode()}
        return pa.table(cols).replace_schema_metadata(meta)

    def take(self, weights: np.ndarray) -> "SegmentCounts":
        """The segments with multiplicities ``weights`` [S] summed into one pseudo-segment."""
        w = np.asarray(weights, np.float64)

        def ws(a: np.ndarray) -> np.ndarray:
            return np.tensordot(w, a, axes=(0, 0))[None]

        return SegmentCounts(
            segments=["<sum>"], frames=ws(self.frames), predictions=ws(self.predictions),
            false_positives=ws(self.false_positives), duplicate_false_positives=ws(self.duplicate_false_positives),
            num_gt={L: ws(v) for L, v in self.num_gt.items()}, tp=ws(self.tp), fp=ws(self.fp), sum_ha=ws(self.sum_ha),
            fn={L: ws(v) for L, v in self.fn.items()},
        )


def build_segment_counts(
    segments: list[str],
    frame_segment: np.ndarray,
    pred_frame: np.ndarray,
    pred_label: np.ndarray,
    outcome: np.ndarray,
    class_counts_by_code: dict[int, ClassCounts],
    class_codes: tuple[int, ...],
) -> SegmentCounts:
    """Assemble the counts of one selection.

    ``frame_segment`` [F] segment of each frame; ``pred_frame`` / ``pred_label`` /
    ``outcome`` [N] the selected predictions and their outcome codes (:mod:`conquer.eval.outcomes`);
    ``class_counts_by_code`` the per-segment counts of each class
    (``class_counts(..., groups=(.., .., S)).counts``).
    """
    S, K = len(segments), len(class_codes)
    seg = frame_segment[pred_frame]
    frames = np.bincount(frame_segment, minlength=S).astype(np.int64)

    def per_class(mask: np.ndarray) -> np.ndarray:
        out = np.zeros((S, K), np.int64)
        for k, code in enumerate(class_codes):
            m = mask & (pred_label == code)
            out[:, k] = np.bincount(seg[m], minlength=S)
        return out

    fp_mask = (outcome == FP) | (outcome == DUPLICATE_FP)
    cc = [class_counts_by_code[code] for code in class_codes]
    return SegmentCounts(
        segments=list(segments), frames=frames,
        predictions=per_class(np.ones(len(pred_frame), bool)),
        false_positives=per_class(fp_mask), duplicate_false_positives=per_class(outcome == DUPLICATE_FP),
        num_gt={L: np.stack([c.num_gt[L] for c in cc], 1) for L in LEVELS},
        tp=np.stack([c.tp for c in cc], 1), fp=np.stack([c.fp for c in cc], 1),
        sum_ha=np.stack([c.sum_ha for c in cc], 1), fn={L: np.stack([c.fn[L] for c in cc], 1) for L in LEVELS},
    )


def read_segment_counts(path: str | Path) -> SegmentCounts:
    """Read ``segment_counts.parquet`` (a file or the variant folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    if not path.is_file():
        raise DataError("no per-segment counts: re-run `conquer eval` (this file is written since the bootstrap)", path)
    try:
        t = pq.read_table(path, page_checksum_verification=True)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"not a readable parquet file ({first_line(exc)})", path) from None
    segments = list(dict.fromkeys(t.column("segment").to_pylist()))
    K = len(CLASS_NAMES)
    if t.num_rows != len(segments) * K or t.column("class").to_pylist()[:K] != list(CLASS_NAMES):
        raise DataError(f"expected one row per segment and class ({', '.join(CLASS_NAMES)})", path)
    S = len(segments)

    def col(name: str) -> np.ndarray:
        return t.column(name).to_numpy().reshape(S, K)

    def lists(name: str) -> np.ndarray:
        return np.stack(t.column(name).to_numpy(zero_copy_only=False)).reshape(S, K, -1)

    return SegmentCounts(
        segments=segments, frames=col("frames")[:, 0], predictions=col("predictions"),
        false_positives=col("false_positives"), duplicate_false_positives=col("duplicate_false_positives"),
        num_gt={L: col(f"num_gt_l{L}") for L in LEVELS}, tp=lists("tp"), fp=lists("fp"), sum_ha=lists("sum_ha"),
        fn={L: lists(f"fn_l{L}") for L in LEVELS},
    )


def figures(counts: SegmentCounts, weights: np.ndarray | None = None,
            names: tuple[str, ...] = FIGURES) -> dict[str, float | None]:
    """The figures ``names`` (default all: mAP / mAPH at both levels and the sparsity
    figures) of the segments weighted by ``weights`` [S] (default: each once), as
    ``conquer eval`` computes them on those frames.

    A class without GTs at a level is left out of that level's mean, as in ``metrics.json``.
    """
    c = counts if weights is None else counts.take(weights)
    out: dict[str, float | None] = {}
    for L in (L for L in LEVELS if f"mAP/L{L}" in names or f"mAPH/L{L}" in names):
        aps, aphs = [], []
        for k in range(len(CLASS_NAMES)):
            if c.num_gt[L][:, k].sum() == 0:
                continue
            cls = ClassCounts(tp=c.tp[:, k].sum(0), fp=c.fp[:, k].sum(0), fn={L: c.fn[L][:, k].sum(0)},
                              sum_ha=c.sum_ha[:, k].sum(0), num_gt={L: int(c.num_gt[L][:, k].sum())})
            p, ph, r = precision_recall(cls, L)
            aps.append(average_precision(p, r))
            aphs.append(average_precision(ph, r))
        out[f"mAP/L{L}"] = mean_present(aps)
        out[f"mAPH/L{L}"] = mean_present(aphs)
    frames = float(c.frames.sum())
    for name, arr in (("predictions/scene", c.predictions), ("FP/scene", c.false_positives),
                      ("duplicate FP/scene", c.duplicate_false_positives)):
        out[name] = float(arr.sum() / frames) if frames else 0.0
    return {k: out[k] for k in names}
