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

from conquer.box_table import BOX_COLUMNS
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
    """``<context_name>/<frame_timestamp_micros>`` of each object [n]."""
    return pc.binary_join_element_wise(cols.context, pc.cast(pa.array(cols.timestamp), pa.string()), "/")


def _where(cols: ObjectColumns, row: int, first: int) -> str:
    """An object as messages name it: its index in the file, context and timestamp."""
    return f"object {first + row} (context {cols.context[row].as_py()!r}, timestamp {int(cols.timestamp[row])})"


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
    _refuse(~np.isfinite(cols.box).all(axis=1), cols, first, "with a NaN/inf box value", path)
    known = np.isin(cols.type, (*CLASS_TYPES, TYPE_SIGN))
    _refuse(~known, cols, first, "of a type the detection metric does not score", path,
            lambda r: f"type {int(cols.type[r])} ({_TYPE_NAMES.get(int(cols.type[r]), 'not a Label.Type')})")
    if prediction:
        score = cols.score
        _refuse(~((score >= 0) & (score <= 1)), cols, first, "with a score outside [0, 1]", path,
                lambda r: f"score {float(score[r]):g}")


def _chunks(path: Path) -> Iterator[tuple[int, ObjectColumns]]:
    """(index of the chunk's first object, columns) of an Objects file; DataError for a malformed one."""
    first = 0
    try:
        for cols in read_objects(path):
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


@dataclass
class ObjectsRead:
    """Every object of the prediction files, validated, before their frames are coded: what can be read
    while the ground truth is (it needs no frame list)."""

    chunks: list[tuple[pa.Array, np.ndarray, np.ndarray, np.ndarray]]  # frame ids, box, type, score

    def coded(self, frames: FrameList) -> ObjectsPredictions:
        """Frame codes into ``frames``; frames outside a closed list are counted and dropped, signs too."""
        parts: list[tuple[np.ndarray, ...]] = []
        extra = signs = 0
        first_extra = None
        for fid, box, typ, score in self.chunks:
            code = frames.codes(fid)
            sign = typ == TYPE_SIGN
            outside = code < 0
            if outside.any() and first_extra is None:
                first_extra = fid[int(np.flatnonzero(outside)[0])].as_py()
            extra += int((outside & ~sign).sum())
            signs += int(sign.sum())
            keep = ~outside & ~sign
            parts.append((code[keep], box[keep].astype(np.float32), typ[keep].astype(np.int64), score[keep]))
        if not parts:
            parts.append((np.zeros(0, np.int64), np.zeros((0, 7), np.float32), np.zeros(0, np.int64),
                          np.zeros(0, np.float32)))
        frame, box, label, score = (np.concatenate(c) for c in zip(*parts))
        return ObjectsPredictions(frame, box, label, score, extra, signs, first_extra)


def read_prediction_objects(paths: Sequence[Path]) -> ObjectsRead:
    """Every object of the prediction files, validated (the refusals above), in file order."""
    chunks = []
    for path in paths:
        if path.is_file() and path.stat().st_size == 0:
            raise DataError("empty file (0 bytes), expected a WOD Objects file of predictions", path)
        for first, cols in _chunks(path):
            _check(cols, first, path, prediction=True)
            chunks.append((frame_ids_of(cols), cols.box, cols.type, cols.score))
    return ObjectsRead(chunks)


def objects_ground_truth(path: Path) -> tuple[pa.Table, list[str]]:
    """An Objects ground-truth file -> (a GT box table with its ``level`` column, frame ids in file order)."""
    tables = []
    for first, cols in _chunks(path):
        _check(cols, first, path, prediction=False)
        fid = frame_ids_of(cols)
        box = cols.box.astype(np.float32)
        npts = np.maximum(cols.num_points, 0).astype(np.int64)
        tables.append(pa.table({
            "frame_id": fid, **{c: box[:, i] for i, c in enumerate(BOX_COLUMNS)},
            "label": cols.type.astype(np.int64), "num_points": npts, "difficulty": cols.difficulty.astype(np.int64),
            "level": official_levels(cols.difficulty, npts), "id": cols.id}))
    if not tables:
        raise DataError("no objects: an Objects ground-truth file must hold the labelled boxes", path)
    table = pa.concat_tables(tables)
    return table, pc.unique(table.column("frame_id")).to_pylist()
