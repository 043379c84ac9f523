"""`conquer export`: a prediction parquet -> a WOD ``metrics_pb2.Objects`` submission file.

The file is a serialized ``waymo.open_dataset.Objects`` (what the WOD ``create_submission``
tool takes as input and wraps into a ``submission_pb2.Submission``). Each prediction row
becomes one ``Object``: ``object.box`` from ``x, y, z, length, width, height, heading``,
``object.type`` = ``label``, ``object.id`` = the row index, ``score``, and
``context_name`` / ``frame_timestamp_micros`` from the ``frame_id``.

It is written in chunks of ``Objects`` messages: concatenated serializations of one
message are, by the protobuf wire format, the serialization of their merge (repeated
fields append), so the bytes equal those of one ``Objects`` holding every object (but
for the last object's field order where that avoids a trailing 0x0A byte, see
:func:`_no_trailing_newline`). Scores must lie in [0, 1], as WOD requires.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from conquer.box_table import (
    PRED_COLUMNS,
    box_array,
    check_columns,
    check_finite,
    check_labels,
    column_array,
    read_parquet,
)
from conquer.errors import ConquerError, DataError
from conquer.files import AtomicFile
from conquer.frame_id import split_frame_id
from conquer.wod.submission_protos import Object, Objects

FORMATS = ("wod-bin",)
_CHUNK = 100_000


def _frames(table: pa.Table, path: Path) -> tuple[np.ndarray, list[str], list[int], np.ndarray]:
    """The frame_id column -> (per-row ids, segment and timestamp per distinct id, row -> distinct index)."""
    col = table.column("frame_id")
    if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
        raise DataError(f"frame_id column has type {col.type}, expected strings '<segment>/<timestamp_micros>'", path)
    if col.null_count:
        first = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
        raise DataError(f"{col.null_count} row(s) with a missing frame_id (first: row {first})", path)
    enc = pc.dictionary_encode(col).combine_chunks()
    distinct = enc.dictionary.to_pylist()
    inverse = enc.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    segments, stamps = [], []
    for f in distinct:
        try:
            seg, ts = split_frame_id(f)
        except ValueError as exc:
            raise DataError(str(exc), path) from None
        if not -(2**63) <= ts < 2**63:
            raise DataError(f"frame timestamp out of int64 range: {f!r}", path)
        segments.append(seg)
        stamps.append(ts)
    return np.asarray(distinct, dtype=object)[inverse], segments, stamps, inverse


def export_wod_bin(predictions: str | Path, out: str | Path) -> int:
    """Write the predictions of a parquet as a WOD ``Objects`` file; returns the number of objects.

    The input is validated (columns, finite values, scores in [0, 1], labels 1/2/4, frame ids) before anything
    is written; the output appears atomically (temp file + fsync + rename), never half-written.
    """
    predictions, out = Path(predictions), Path(out)
    table = read_parquet(predictions, "predictions")
    check_columns(table, PRED_COLUMNS, predictions, "predictions")
    fids, segments, stamps, inverse = _frames(table, predictions)
    box = box_array(table)
    score = column_array(table, "score").astype(np.float64)
    label = column_array(table, "label")
    if len(fids):  # check_finite cannot reshape an empty array
        check_finite(box, "box values", predictions, fids)
        check_finite(score, "scores", predictions, fids)
    out_of_range = (score < 0) | (score > 1)
    if out_of_range.any():
        first = int(np.flatnonzero(out_of_range)[0])
        raise DataError(
            f"{int(out_of_range.sum())} row(s) with a score outside [0, 1], which WOD requires "
            f"(first: row {first}, score {score[first]:g})",
            predictions,
        )
    check_labels(label, predictions)

    if out.is_dir():
        raise ConquerError(f"--out is a directory, expected a file path: {out}")
    with AtomicFile(out, fsync=True) as fh:
        for start in range(0, len(fids), _CHUNK):
            msg = _chunk(box, score, label, segments, stamps, inverse, start, start + _CHUNK)
            data = msg.SerializeToString()
            if start + _CHUNK >= len(fids):
                data = _no_trailing_newline(data, msg.objects[-1])
            fh.write(data)
    return len(fids)


def _no_trailing_newline(data: bytes, last) -> bytes:
    """Make the file not end in byte 0x0A, which WOD's ``create_submission`` strips before parsing.

    The file ends with the last object's last field, ``frame_timestamp_micros``; its varint
    can end in 0x0A (e.g. timestamp 10). Then the last object is re-encoded with its
    ``object`` field last (field order is free on the wire; same length, so the length
    prefix stays valid): a Label ends with its ``id``, decimal digits.
    """
    if not data.endswith(b"\n"):
        return data
    size = last.ByteSize()
    rest = Object()
    rest.CopyFrom(last)
    rest.ClearField("object")
    label = Object()
    label.object.CopyFrom(last.object)
    body = rest.SerializeToString() + label.SerializeToString()
    assert len(body) == size and data.endswith(last.SerializeToString()) and not body.endswith(b"\n")
    return data[:-size] + body


def _chunk(box, score, label, segments, stamps, inverse, start: int, stop: int) -> Objects:
    msg = Objects()
    rows = zip(
        range(start, min(stop, len(box))),
        box[start:stop].tolist(),
        score[start:stop].tolist(),
        label[start:stop].astype(np.int64).tolist(),
        inverse[start:stop].tolist(),
    )
    for i, (x, y, z, length, width, height, heading), s, lab, f in rows:
        o = msg.objects.add()
        o.score = s
        o.context_name = segments[f]
        o.frame_timestamp_micros = stamps[f]
        lbl = o.object
        lbl.type = lab
        lbl.id = str(i)
        b = lbl.box
        b.center_x, b.center_y, b.center_z = x, y, z
        b.length, b.width, b.height, b.heading = length, width, height, heading
    return msg
