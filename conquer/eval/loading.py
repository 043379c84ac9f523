"""Eval's inputs -> validated :class:`Boxes`: predictions from a box table or WOD ``Objects`` files,
ground truth from a prepared cache split, a box table, an ``Objects`` file or WOD segments.

The table format is :mod:`conquer.box_table`'s, the ``Objects`` one :mod:`conquer.eval.objects_input`'s.
Frames are integer codes into the eval's :class:`FrameList` (the ground truth's frames, frames
without objects included), so every array here is flat over frames.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from conquer.box_table import (
    GT_COLUMNS,
    PRED_COLUMNS,
    ParquetColumns,
    PredictionOrigin,
    PredictionSource,
    box_array,
    check_columns,
    check_finite,
    check_labels,
    column_array,
    listed_frame_ids,
    read_schema_metadata,
)
from conquer.classes import CLASS_TYPES, TYPE_SIGN
from conquer.errors import DataError
from conquer.eval.input_files import ground_truth_kind
from conquer.eval.objects_input import FrameList, ObjectsRead, objects_ground_truth, read_prediction_objects
from conquer.eval.wod_metrics import effective_level
from conquer.files import sha256_file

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
    ids: pa.Array | None = None  # [N] object ids (strings), ground truth only
    level: np.ndarray | None = None  # [N] int64 effective level (1, 2), ground truth only

    def __post_init__(self) -> None:
        if self.level is None and self.difficulty is not None and self.num_points is not None:
            self.level = effective_level(self.difficulty, self.num_points)

    def take(self, mask: np.ndarray) -> Boxes:
        """The boxes of a boolean mask [N]: these boxes themselves where it keeps them all (nothing writes
        into a Boxes' arrays, so they are shared rather than copied)."""
        if mask.all():
            return self
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Boxes(**{k: (None if v is None else v.filter(pa.array(mask)) if isinstance(v, pa.Array) else v[mask])
                        for k, v in values.items()})


class _LazyFrameIds:
    """Row -> frame id, read from the table only when an error message needs one."""

    def __init__(self, table: pa.Table | ParquetColumns):
        self.col = table.column("frame_id")

    def __getitem__(self, row: int) -> str:
        return self.col[row].as_py()


def _refuse_extra(count: int, first: str | None, path: Path) -> None:
    raise DataError(f"{count} prediction(s) of frames not in the ground truth (first: {first}); pass "
                    "--allow-extra-frames to drop them", path)


@dataclass
class TableRead:
    """A prediction table, read and validated, before its frames are coded."""

    table: ParquetColumns
    box: np.ndarray
    score: np.ndarray
    label: np.ndarray
    path: Path


@dataclass
class PredictionsRead:
    """Predictions as read from their files (``objects`` or ``table``), before their frames are coded:
    what can be read while the ground truth is (it needs no frame list)."""

    files: Sequence[Path]
    objects: ObjectsRead | None = None
    table: TableRead | None = None

    def coded(self, frames: FrameList, allow_extra_frames: bool) -> tuple[Boxes, int, list[str]]:
        """(boxes, number of dropped rows of frames outside the ground truth, notes); an open frame list
        takes their frames in instead."""
        if self.objects is not None:
            got = self.objects.coded(frames)
            if got.extra and not allow_extra_frames:
                _refuse_extra(got.extra, got.first_extra, self.files[0])
            notes = [f"dropped {got.signs} predicted sign(s): the metric here scores vehicles, pedestrians and "
                     "cyclists"] if got.signs else []
            return Boxes(frame=got.frame, box=got.box, label=got.label, score=got.score), got.extra, notes
        return _coded_table(self.table, frames, allow_extra_frames)


def read_predictions(kind: str, files: Sequence[Path]) -> PredictionsRead:
    """Read and validate the predictions (``kind`` and ``files`` of :func:`prediction_files`: one parquet
    table, or Objects files)."""
    if kind == "objects":
        return PredictionsRead(files, objects=read_prediction_objects(files))
    path = files[0]
    table = ParquetColumns(path, "predictions", dictionary=("frame_id",))
    check_columns(table, PRED_COLUMNS, path, "predictions")
    fids = _LazyFrameIds(table)
    # The metric's precision: a box value or score past float32's range reads as inf, refused below.
    box, score = box_array(table, np.float32), column_array(table, "score", np.float32)
    label = column_array(table, "label", np.int64)
    check_finite(box, "box values", path, fids)
    check_finite(score, "scores", path, fids)
    check_labels(label, path)
    return PredictionsRead(files, table=TableRead(table, box, score, label, path))


def _coded_table(read: TableRead, frames: FrameList, allow_extra_frames: bool) -> tuple[Boxes, int, list[str]]:
    fids = _LazyFrameIds(read.table)
    frame = frames.codes(read.table.column("frame_id"))
    extra = frame < 0
    if extra.any() and not allow_extra_frames:
        rows = np.flatnonzero(extra)
        names = {fids[int(r)] for r in rows[:_MAX_NAMED_FRAMES]}
        more = "+" if len(rows) > _MAX_NAMED_FRAMES else ""
        raise DataError(
            f"{int(extra.sum())} prediction(s) in {len(names)}{more} frame(s) not in the "
            f"ground truth (first: {fids[int(rows[0])]}); pass --allow-extra-frames to drop them",
            read.path,
        )
    boxes = Boxes(frame=frame, box=read.box, label=read.label, score=read.score).take(~extra)
    return boxes, int(extra.sum()), []


def load_ground_truth_table(path: str | Path) -> tuple[ParquetColumns, list[str]]:
    """Ground-truth parquet -> (table, all frame ids incl. frames without objects)."""
    path = Path(path)
    table = ParquetColumns(path, "ground truth", dictionary=("frame_id",))
    check_columns(table, GT_COLUMNS, path, "ground truth")
    frames = list(dict.fromkeys(listed_frame_ids(table)))
    seen = set(frames)
    frames += [f for f in pc.unique(table.column("frame_id")).to_pylist() if f not in seen]
    return table, frames


@dataclass
class GroundTruthInput:
    """A ground truth as read: its box table (or, from an Objects file, its boxes), its frames and where it
    came from."""

    table: pa.Table | ParquetColumns | None
    frames: FrameList
    source: str
    boxes: Boxes | None = None

    def validated(self) -> Boxes:
        """The ground truth as :class:`Boxes` (the table's validated by :func:`ground_truth_from_table`)."""
        return self.boxes if self.boxes is not None else ground_truth_from_table(self.table, self.frames, self.source)


def load_ground_truth(cache: str | Path | None, ground_truth: str | Path | None) -> GroundTruthInput:
    """The GT of a prepared cache split, or of ``ground_truth``: a GT parquet, a WOD Objects file, or WOD
    segments (v1 .tfrecord files or a v2 root). One of ``cache`` / ``ground_truth`` is None."""
    if cache is not None:
        from conquer.data.cache import CacheSplit

        split = CacheSplit(cache)
        return GroundTruthInput(split.labels_table(), FrameList(list(split.frame_ids)), str(cache))
    path = Path(ground_truth)
    kind = ground_truth_kind(path)
    if kind == "objects":
        got = objects_ground_truth(path)
        boxes = Boxes(frame=got.frame, box=got.box, label=got.label, num_points=got.num_points,
                      difficulty=got.difficulty, ids=got.ids, level=got.level)
        return GroundTruthInput(None, FrameList(got.frame_ids, open=True), str(path), boxes)
    if kind == "segments":
        from conquer.eval.segment_truth import segments_ground_truth

        table, frame_ids = segments_ground_truth(path)
        return GroundTruthInput(table, FrameList(frame_ids), str(path))
    table, frame_ids = load_ground_truth_table(path)
    return GroundTruthInput(table, FrameList(frame_ids), str(path))


def ground_truth_from_table(table: pa.Table | ParquetColumns, frames: FrameList, path: str | Path) -> Boxes:
    """Validate a GT table into :class:`Boxes`, signs dropped; the level is the table's ``level`` column
    where it has one (an Objects file's, by the official tool's rule), else WOD's effective level."""
    path = Path(path)
    fids = _LazyFrameIds(table)
    box = box_array(table, np.float32)
    check_finite(box, "box values", path, fids)
    label = column_array(table, "label", np.int64)
    bad = ~np.isin(label, (*CLASS_TYPES, TYPE_SIGN))
    if bad.any():
        raise DataError(f"unknown ground-truth label {label[bad][0].item()!r} in {int(bad.sum())} row(s)", path)
    keep = label != TYPE_SIGN  # signs are not evaluated
    ids = (table.column("id").combine_chunks().cast(pa.string()) if "id" in table.column_names
           else pc.binary_join_element_wise("gt", pc.cast(pa.array(np.arange(table.num_rows)), pa.string()), ""))
    num_points, difficulty = column_array(table, "num_points", np.int64), column_array(table, "difficulty", np.int64)
    level = column_array(table, "level", np.int64) if "level" in table.column_names else None
    return Boxes(frame=frames.codes(table.column("frame_id")), box=box, label=label, num_points=num_points,
                 difficulty=difficulty, ids=ids, level=level).take(keep)


def prediction_source(path: str | Path) -> PredictionSource | None:
    """What ``conquer predict`` recorded it kept (from the schema only); None without a record."""
    path = Path(path)
    return PredictionSource.from_metadata(read_schema_metadata(path), path)


def prediction_origin(path: str | Path) -> PredictionOrigin | None:
    """The checkpoint ``conquer predict`` recorded it used (from the schema only); None without a record."""
    path = Path(path)
    return PredictionOrigin.from_metadata(read_schema_metadata(path), path)


def file_digest(paths: Sequence[str | Path]) -> str:
    """Short sha256 of the prediction files (of the one file's bytes, or of their digests in order), for
    metrics.json meta."""
    if len(paths) == 1:
        return sha256_file(paths[0])[:16]
    return hashlib.sha256("".join(sha256_file(p) for p in paths).encode()).hexdigest()[:16]


@dataclass
class EvalInputs:
    """What an eval reads: the ground truth as read (its frames and source) and as boxes, the predictions
    coded into its frames, the rows dropped for frames outside it, notes, and the files' digest."""

    truth: GroundTruthInput
    gt: Boxes
    pred: Boxes
    dropped: int
    notes: list[str]
    predictions_sha256: str


def read_inputs(kind: str, files: Sequence[Path], cache: str | Path | None, ground_truth: str | Path | None,
                allow_extra_frames: bool) -> EvalInputs:
    """Read and validate the ground truth and the predictions (``kind`` and ``files`` of
    :func:`prediction_files`).

    The prediction files are read and hashed on threads while the ground truth is read (the decoder,
    Arrow, numpy and hashlib release the GIL): ~0.3 s of a WOD-val eval of .bin files on 2 cores. A bad
    ground truth is still the error shown, as it was read first, and without waiting for the predictions.
    """
    pool = ThreadPoolExecutor(2)
    try:
        reading, digest = pool.submit(read_predictions, kind, files), pool.submit(file_digest, files)
        truth = load_ground_truth(cache, ground_truth)
        gt = truth.validated()
        truth.table = truth.boxes = None  # the boxes hold what the eval needs
        pred, dropped, notes = reading.result().coded(truth.frames, allow_extra_frames)
        del reading  # the files' columns as read: the boxes hold what the eval needs
        return EvalInputs(truth, gt, pred, dropped, notes, digest.result())
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
