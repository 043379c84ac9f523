"""Eval's inputs from WOD ``Objects`` files (``.bin``): predictions of any WOD detector, and ground truth
as the official ``compute_detection_metrics_main`` reads it.

A frame is ``<context_name>/<frame_timestamp_micros>``, as conquer's frame ids. What the metric
ignores is ignored (``object.id`` of predictions, metadata, ``overlap_with_nlz``, camera boxes);
what it cannot score is refused in one line naming the object: a score outside [0, 1], a type
that is not a ``Label.Type`` of the detection metric (1 vehicle, 2 pedestrian, 3 sign, 4 cyclist),
a box that is missing or not finite, an object without context name or timestamp. Predicted signs
are dropped with a note (the metric here scores vehicles, pedestrians and cyclists).

Ground truth follows the official tool (``metrics/tools/compute_detection_metrics_main.cc``): a box
with ``num_lidar_points_in_box <= 0`` is not evaluated, and the level is the box's
``detection_difficulty_level`` where it is LEVEL_1 or LEVEL_2, else LEVEL_2 for <= 5 points and
LEVEL_1 above. An ``Objects`` file holds no frame without objects, so, as the official tool does,
frames of the predictions that the ground truth lacks are frames too (all their predictions false
positives).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from conquer.classes import CLASS_TYPES, TYPE_SIGN
from conquer.errors import DataError
from conquer.eval.wod_metrics import official_levels
from conquer.wod.objects_file import (
    PRESENT_BOX,
    PRESENT_CONTEXT,
    PRESENT_TIMESTAMP,
    ObjectColumns,
    ObjectsFileError,
    read_objects,
)

_TYPE_NAMES = {0: "TYPE_UNKNOWN", 1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN", 4: "TYPE_CYCLIST"}


@dataclass
class FrameList:
    """The frames of an eval: ids in order, and whether ids outside it may join (``open``: ground truth
    that cannot list frames without objects)."""

    ids: list[str]
    open: bool = False

    def codes(self, frame_id: pa.Array | pa.ChunkedArray) -> np.ndarray:
        """frame ids [N] -> frame index [N], in Arrow's kernels; -1 for frames not listed, unless the list
        is open (they join it). A dictionary column (parquet's own encoding, read as such) is looked up
        by its dictionary alone: ~40k frames rather than ~1M rows hashed."""
        known = pa.array(self.ids, pa.string())
        chunks = frame_id.chunks if isinstance(frame_id, pa.ChunkedArray) else [frame_id]
        if chunks and all(pa.types.is_dictionary(c.type) for c in chunks):
            idx = np.concatenate([_dictionary_codes(c, known) for c in chunks])
        else:
            frame_id = frame_id.cast(pa.string())
            idx = pc.index_in(frame_id, value_set=known).fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
        if self.open and (idx < 0).any():
            joining = pc.unique(pc.drop_null(pc.filter(frame_id, pa.array(idx < 0)))).to_pylist()
            if joining:  # a null frame id joins nothing: it stays -1
                self.ids.extend(joining)
                return self.codes(frame_id)
        return idx


def _dictionary_codes(chunk: pa.DictionaryArray, known: pa.Array) -> np.ndarray:
    """Each row's index in ``known`` [n] int64 (-1 if absent or null), looked up once per dictionary entry."""
    lookup = pc.index_in(chunk.dictionary.cast(pa.string()), value_set=known).fill_null(-1)
    # A last entry -1 that null rows point at (an all-null chunk has an empty dictionary).
    lookup = np.r_[lookup.to_numpy(zero_copy_only=False).astype(np.int64), -1]
    return lookup[chunk.indices.fill_null(len(chunk.dictionary)).to_numpy(zero_copy_only=False)]


def frame_ids_of(cols: ObjectColumns) -> pa.Array:
    """``<context_name>/<frame_timestamp_micros>`` of each run of objects [r]."""
    return pc.binary_join_element_wise(cols.run_context, pc.cast(pa.array(cols.run_timestamp), pa.string()), "/")


def _where(cols: ObjectColumns, row: int, first: int) -> str:
    """An object as messages name it: its index in the file, context and timestamp."""
    run = cols.run_of(row)
    return (f"object {first + row} (context {cols.run_context[run].as_py()!r}, "
            f"timestamp {int(cols.run_timestamp[run])})")


def _refuse(bad: np.ndarray, cols: ObjectColumns, first: int, what: str, path: Path, value=None) -> None:
    """A DataError naming the first object of ``bad`` [n] and how many there are, if any."""
    if not bad.any():
        return
    row = int(np.flatnonzero(bad)[0])
    shown = "" if value is None else f" {value(row)}"
    raise DataError(f"{int(bad.sum())} object(s) {what} (first: {_where(cols, row, first)}{shown})", path)


def _check(cols: ObjectColumns, first: int, path: Path, prediction: bool) -> None:
    """The refusals common to predictions and ground truth, then the predictions' score range."""
    need = PRESENT_CONTEXT | PRESENT_TIMESTAMP
    _refuse((cols.present & need) != need, cols, first, "without context_name or frame_timestamp_micros", path)
    _refuse((cols.present & PRESENT_BOX) == 0, cols, first, "without a box (object.box)", path)
    # The box as the metric reads it (float32): a double past float32's range is inf, as in a box table.
    _refuse(~np.isfinite(cols.box).all(axis=1), cols, first, "with a NaN/inf box value (in float32)", path)
    known = np.isin(cols.type, (*CLASS_TYPES, TYPE_SIGN))
    _refuse(~known, cols, first, "of a type the detection metric does not score", path,
            lambda r: f"type {int(cols.type[r])} ({_TYPE_NAMES.get(int(cols.type[r]), 'not a Label.Type')})")
    if prediction:
        score = cols.score
        _refuse(~((score >= 0) & (score <= 1)), cols, first, "with a score outside [0, 1]", path,
                lambda r: f"score {float(score[r]):g}")


def _chunks(path: Path, ids: bool) -> Iterator[tuple[int, ObjectColumns]]:
    """(index of the chunk's first object, columns) of an Objects file; DataError for a malformed one."""
    first = 0
    try:
        for cols in read_objects(path, ids=ids):
            yield first, cols
            first += len(cols)
    except ObjectsFileError as exc:
        raise DataError(f"not a well-formed WOD Objects file: {exc}", path) from None
    except OSError as exc:
        raise DataError(f"cannot read ({exc.strerror or exc})", path) from None


@dataclass
class ObjectsPredictions:
    """Predictions of Objects files as flat columns (frame codes into the eval's FrameList)."""

    frame: np.ndarray
    box: np.ndarray  # [N, 7] float32
    label: np.ndarray  # [N] int64
    score: np.ndarray  # [N] float32
    extra: int = 0  # objects of frames outside a closed frame list (dropped)
    signs: int = 0  # predicted signs (dropped)
    first_extra: str | None = None  # the first such object's frame


def _kept(keep: np.ndarray, *columns: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rows ``keep`` [n] of each column: the columns themselves when it keeps them all (no copy)."""
    return columns if keep.all() else tuple(c[keep] for c in columns)


@dataclass
class ObjectsRead:
    """Every object of the prediction files, validated, before their frames are coded: what can be read
    while the ground truth is (it needs no frame list). Frames per run of objects."""

    frame_id: pa.Array  # [R] the frame of each run
    run_length: np.ndarray  # [R] int64 objects per run
    box: np.ndarray  # [N, 7] float32
    type: np.ndarray  # [N] int64
    score: np.ndarray  # [N] float32

    def coded(self, frames: FrameList) -> ObjectsPredictions:
        """Frame codes into ``frames``; frames outside a closed list are counted and dropped, signs too."""
        run_code = frames.codes(self.frame_id)  # one lookup per run, not per object
        outside_run = np.flatnonzero(run_code < 0)
        first_extra = self.frame_id[int(outside_run[0])].as_py() if len(outside_run) else None
        code = np.repeat(run_code, self.run_length)
        sign = self.type == TYPE_SIGN
        outside = code < 0
        keep = ~outside & ~sign
        frame, box, label, score = _kept(keep, code, self.box, self.type, self.score)
        return ObjectsPredictions(frame, box, label, score, int((outside & ~sign).sum()), int(sign.sum()),
                                  first_extra)


def read_prediction_objects(paths: Sequence[Path]) -> ObjectsRead:
    """Every object of the prediction files, validated (the refusals above), in file order."""
    parts: list[ObjectColumns] = []
    for path in paths:
        if path.is_file() and path.stat().st_size == 0:
            raise DataError("empty file (0 bytes), expected a WOD Objects file of predictions", path)
        for first, cols in _chunks(path, ids=False):
            _check(cols, first, path, prediction=True)
            parts.append(cols)
    if not parts:
        return ObjectsRead(pa.array([], pa.string()), np.zeros(0, np.int64), np.zeros((0, 7), np.float32),
                           np.zeros(0, np.int64), np.zeros(0, np.float32))
    return ObjectsRead(
        frame_id=pa.concat_arrays([frame_ids_of(c) for c in parts]),
        run_length=np.concatenate([c.run_length for c in parts]),
        box=np.concatenate([c.box for c in parts]), type=np.concatenate([c.type for c in parts], dtype=np.int64),
        score=np.concatenate([c.score for c in parts]))


@dataclass
class ObjectsTruth:
    """An Objects ground truth as flat columns, signs dropped: frames [N] int64 index into ``frame_ids``
    (the file's frames in order of first appearance), box [N, 7] float32, label, num_points (negatives as
    0), difficulty and the official tool's level [N] int64, object ids [N]."""

    frame_ids: list[str]
    frame: np.ndarray
    box: np.ndarray
    label: np.ndarray
    num_points: np.ndarray
    difficulty: np.ndarray
    level: np.ndarray
    ids: pa.Array


def objects_ground_truth(path: Path) -> ObjectsTruth:
    """An Objects ground-truth file -> its columns, validated (the refusals above)."""
    parts = []
    for first, cols in _chunks(path, ids=True):
        _check(cols, first, path, prediction=False)
        parts.append(cols)
    if not parts:
        raise DataError("no objects: an Objects ground-truth file must hold the labelled boxes", path)
    # Dictionary indices are in order of first appearance: the frames' order in the file.
    frames = pc.dictionary_encode(pa.concat_arrays([frame_ids_of(c) for c in parts]))
    run_code = frames.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    run_end = np.cumsum([len(c.run_timestamp) for c in parts])
    columns = []
    for cols, codes in zip(parts, np.split(run_code, run_end[:-1])):
        keep = cols.type != TYPE_SIGN
        npts = np.maximum(cols.num_points, 0)
        frame, box, label, npts, diff = _kept(keep, np.repeat(codes, cols.run_length), cols.box, cols.type, npts,
                                              cols.difficulty)
        columns.append((frame, box, label, npts, diff, official_levels(diff, npts),
                        cols.id if keep.all() else cols.id.filter(pa.array(keep))))
    frame, box, label, npts, diff, level, ids = zip(*columns)
    return ObjectsTruth(
        frames.dictionary.to_pylist(), np.concatenate(frame), np.concatenate(box),
        *(np.concatenate(c, dtype=np.int64) for c in (label, npts, diff, level)), pa.concat_arrays(ids))
