"""Eval's inputs: prediction and ground-truth box tables -> validated :class:`Boxes`.

The file format is :mod:`conquer.box_table`'s. Frames are integer codes into the ground
truth's frame list (frames without objects included), so every array here is flat over frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from conquer.box_table import (
    GT_COLUMNS,
    PRED_COLUMNS,
    PredictionOrigin,
    PredictionSource,
    box_array,
    check_columns,
    check_finite,
    check_labels,
    column_array,
    listed_frame_ids,
    read_parquet,
    read_schema_metadata,
)
from conquer.classes import CLASS_TYPES, TYPE_SIGN
from conquer.errors import DataError

# A listing of the frames of extra-frame predictions stops here (the count stays exact).
_MAX_NAMED_FRAMES = 10_000


@dataclass
class Boxes:
    """A flat set of boxes over frames (predictions or ground truth)."""

    frame: np.ndarray  # [N] int64 index into frame_ids
    box: np.ndarray  # [N, 7] float32
    label: np.ndarray  # [N] WOD type code
    score: np.ndarray | None = None  # [N] float32, predictions only
    num_points: np.ndarray | None = None  # [N] int64, ground truth only
    difficulty: np.ndarray | None = None  # [N] int64 raw difficulty, ground truth only
    ids: np.ndarray | None = None  # [N] object ids, ground truth only

    def take(self, mask: np.ndarray) -> Boxes:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Boxes(**{k: (None if v is None else v[mask]) for k, v in values.items()})


class _LazyFrameIds:
    """Row -> frame id, read from the table only when an error message needs one."""

    def __init__(self, table: pa.Table):
        self.col = table.column("frame_id")

    def __getitem__(self, row: int) -> str:
        return self.col[row].as_py()


def frame_codes(table: pa.Table, frame_index: dict[str, int]) -> np.ndarray:
    """frame_id column -> frame index per row [N] (-1 for unknown frames), in Arrow's C++ kernels."""
    known = pa.array(list(frame_index), pa.string())
    codes = pc.index_in(table.column("frame_id").cast(pa.string()), value_set=known)
    order = np.asarray(list(frame_index.values()), dtype=np.int64)
    idx = codes.to_numpy(zero_copy_only=False)
    out = np.full(len(idx), -1, dtype=np.int64)
    ok = ~np.isnan(idx.astype(np.float64)) if idx.dtype.kind == "f" else np.ones(len(idx), bool)
    out[ok] = order[idx[ok].astype(np.int64)]
    return out


def load_predictions(path: str | Path, frame_index: dict[str, int], allow_extra_frames: bool) -> tuple[Boxes, int]:
    """Read and validate a prediction parquet; returns (boxes, number of dropped extra-frame rows)."""
    path = Path(path)
    table = read_parquet(path, "predictions")
    check_columns(table, PRED_COLUMNS, path, "predictions")
    fids = _LazyFrameIds(table)
    box = box_array(table)
    score = column_array(table, "score").astype(np.float64)
    label = column_array(table, "label")
    check_finite(box, "box values", path, fids)
    check_finite(score, "scores", path, fids)
    check_labels(label, path)
    frame = frame_codes(table, frame_index)
    extra = frame < 0
    if extra.any() and not allow_extra_frames:
        rows = np.flatnonzero(extra)
        names = {fids[int(r)] for r in rows[:_MAX_NAMED_FRAMES]}
        more = "+" if len(rows) > _MAX_NAMED_FRAMES else ""
        raise DataError(
            f"{int(extra.sum())} prediction(s) in {len(names)}{more} frame(s) not in the "
            f"ground truth (first: {fids[int(rows[0])]}); pass --allow-extra-frames to drop them",
            path,
        )
    keep = ~extra
    return (
        Boxes(frame=frame[keep], box=box[keep].astype(np.float32), label=label[keep].astype(np.int64),
              score=score[keep].astype(np.float32)),
        int(extra.sum()),
    )


def load_ground_truth_table(path: str | Path) -> tuple[pa.Table, list[str]]:
    """Ground-truth parquet -> (table, all frame ids incl. frames without objects)."""
    path = Path(path)
    table = read_parquet(path, "ground truth")
    check_columns(table, GT_COLUMNS, path, "ground truth")
    frames = list(dict.fromkeys(listed_frame_ids(table)))
    seen = set(frames)
    frames += [f for f in dict.fromkeys(table.column("frame_id").to_pylist()) if f not in seen]
    return table, frames


def load_ground_truth(cache: str | Path | None, ground_truth: str | Path | None) -> tuple[pa.Table, list[str], str]:
    """The GT of a prepared cache split or of a GT parquet (one of them is None):
    (table, all frame ids, where it came from)."""
    if cache is not None:
        from conquer.data.cache import CacheSplit

        split = CacheSplit(cache)
        frame_ids = list(split.frame_ids)
        return split.labels_table(), frame_ids, str(cache)
    table, frame_ids = load_ground_truth_table(ground_truth)
    return table, frame_ids, str(ground_truth)


def ground_truth_from_table(table: pa.Table, frame_index: dict[str, int], path: str | Path) -> Boxes:
    """Validate a GT table (cache labels or parquet) into :class:`Boxes`, signs dropped."""
    path = Path(path)
    fids = _LazyFrameIds(table)
    box = box_array(table)
    check_finite(box, "box values", path, fids)
    label = column_array(table, "label").astype(np.int64)
    bad = ~np.isin(label, (*CLASS_TYPES, TYPE_SIGN))
    if bad.any():
        raise DataError(f"unknown ground-truth label {label[bad][0].item()!r} in {int(bad.sum())} row(s)", path)
    keep = label != TYPE_SIGN  # signs are not evaluated
    ids = table.column("id").to_pylist() if "id" in table.column_names else [f"gt{i}" for i in range(table.num_rows)]
    return Boxes(
        frame=frame_codes(table, frame_index)[keep],
        box=box[keep].astype(np.float32),
        label=label[keep],
        num_points=column_array(table, "num_points").astype(np.int64)[keep],
        difficulty=column_array(table, "difficulty").astype(np.int64)[keep],
        ids=np.asarray(ids, dtype=object)[keep],
    )


def prediction_source(path: str | Path) -> PredictionSource | None:
    """What ``conquer predict`` recorded it kept (from the schema only); None without a record."""
    path = Path(path)
    return PredictionSource.from_metadata(read_schema_metadata(path), path)


def prediction_origin(path: str | Path) -> PredictionOrigin | None:
    """The checkpoint ``conquer predict`` recorded it used (from the schema only); None without a record."""
    path = Path(path)
    return PredictionOrigin.from_metadata(read_schema_metadata(path), path)
