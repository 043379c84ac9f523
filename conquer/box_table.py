"""Box tables: the parquet format of predictions and ground truth, read, checked and written.

A prediction table (``conquer predict``, any detector; the input of ``conquer eval`` and
``conquer export``) has the columns :data:`PRED_COLUMNS`: ``frame_id``
(``<segment>/<timestamp>``), the box :data:`BOX_COLUMNS` ``x, y, z, length, width,
height, heading`` (vehicle frame, m / rad), ``score`` and ``label`` (WOD type code 1
Vehicle, 2 Pedestrian, 4 Cyclist). ``conquer predict`` records in the file's metadata
(key :data:`PREDICT_META`) what it kept per frame, a :class:`PredictionSource`, and
(key :data:`ORIGIN_META`) the checkpoint it came from, a :class:`PredictionOrigin`.

A ground-truth table has :data:`GT_COLUMNS`: the same box columns plus ``label``,
``num_points`` and the raw ``difficulty`` (optionally ``id``); the frames without objects
are listed in its metadata key :data:`FRAME_IDS_META` (JSON), as
:func:`write_ground_truth` writes it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from conquer.classes import CLASS_TYPES
from conquer.errors import ConquerError, DataError, first_line
from conquer.files import atomic_path

BOX_COLUMNS = ("x", "y", "z", "length", "width", "height", "heading")
PRED_COLUMNS = ("frame_id", *BOX_COLUMNS, "score", "label")
GT_COLUMNS = ("frame_id", *BOX_COLUMNS, "label", "num_points", "difficulty")
#: Ground-truth metadata key: every frame id of the split (JSON list), frames without objects included.
FRAME_IDS_META = b"conquer.frame_ids"
#: Prediction metadata key of what ``conquer predict`` kept (JSON of :class:`PredictionSource`).
PREDICT_META = b"conquer.predict"
#: Prediction metadata key of the checkpoint ``conquer predict`` used (JSON of :class:`PredictionOrigin`).
ORIGIN_META = b"conquer.checkpoint"


@dataclass(frozen=True)
class PredictionSource:
    """What a prediction file holds per frame: the ``top_n`` best of ``pairs_per_frame``
    (query, class) pairs and every pair scoring >= ``score_floor``."""

    top_n: int
    score_floor: float
    pairs_per_frame: int

    def to_json(self) -> bytes:
        return json.dumps({"top_n": self.top_n, "score_floor": self.score_floor,
                           "pairs_per_frame": self.pairs_per_frame}).encode()

    @classmethod
    def from_metadata(cls, metadata: dict[bytes, bytes] | None, path: str | Path) -> PredictionSource | None:
        """The recorded selection of a file's schema metadata; None for files without one (other detectors)."""
        raw = (metadata or {}).get(PREDICT_META)
        if raw is None:
            return None
        try:
            d = json.loads(raw)
            src = cls(int(d["top_n"]), float(d["score_floor"]), int(d["pairs_per_frame"]))
        except (ValueError, TypeError, KeyError):
            raise DataError(f"malformed {PREDICT_META.decode()} metadata {raw[:80]!r}", path) from None
        return src

    def holds_all_pairs(self) -> bool:
        return self.top_n >= self.pairs_per_frame


@dataclass(frozen=True)
class PredictionOrigin:
    """The checkpoint a prediction file came from: its path, training step and config hash
    (``Config.digest()``), under the names eval's ``metrics.json`` meta gives them."""

    checkpoint: str
    checkpoint_step: int | None
    config_sha256: str

    def to_json(self) -> bytes:
        return json.dumps(self.as_meta()).encode()

    def as_meta(self) -> dict:
        return {"checkpoint": self.checkpoint, "checkpoint_step": self.checkpoint_step,
                "config_sha256": self.config_sha256}

    @classmethod
    def from_metadata(cls, metadata: dict[bytes, bytes] | None, path: str | Path) -> PredictionOrigin | None:
        """The recorded checkpoint of a file's schema metadata; None for files without one
        (other detectors, files of older versions)."""
        raw = (metadata or {}).get(ORIGIN_META)
        if raw is None:
            return None
        try:
            d = json.loads(raw)
            step = d["checkpoint_step"]
            return cls(str(d["checkpoint"]), None if step is None else int(step), str(d["config_sha256"]))
        except (ValueError, TypeError, KeyError):
            raise DataError(f"malformed {ORIGIN_META.decode()} metadata {raw[:80]!r}", path) from None


def _require_file(path: Path, what: str) -> None:
    """A missing or empty file is a user error naming ``what`` it should be."""
    if not path.exists():
        raise ConquerError(f"{what} file not found: {path}")
    if path.is_file() and path.stat().st_size == 0:
        raise DataError(f"empty file (0 bytes), expected a parquet {what} table", path)


def _readable(read, path: Path):
    """``read()``, an unreadable parquet file (malformed, a page failing its checksum) a user error."""
    try:
        return read()
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"not a readable parquet file ({first_line(exc)})", path) from None


def read_parquet(path: Path, what: str, dictionary: Sequence[str] = ()) -> pa.Table:
    """Read a parquet table; a missing, empty or unreadable file is a user error naming ``what`` it should be.
    String columns named in ``dictionary`` are read as dictionary arrays, as parquet stores them (no
    string per row)."""
    _require_file(path, what)
    return _readable(lambda: pq.read_table(path, page_checksum_verification=True,
                                           read_dictionary=list(dictionary) or None), path)


class ParquetColumns:
    """A parquet file read a column at a time, when asked for: a table's interface (``column``,
    ``column_names``, ``num_rows``, ``schema``) without the whole table in memory. The eval reads
    ~1M-row tables into numpy arrays: column by column, the peak holds one Arrow column beside them,
    not all (~90 MiB at WOD-val scale, where every fresh MiB is a cost: conquer.eval.memory).
    String columns are kept once read; those named in ``dictionary`` are read as dictionary arrays."""

    def __init__(self, path: Path, what: str, dictionary: Sequence[str] = ()):
        _require_file(path, what)
        self.path = path
        self._file = _readable(lambda: pq.ParquetFile(path, page_checksum_verification=True,
                                                      read_dictionary=list(dictionary) or None), path)
        self.schema = self._file.schema_arrow
        self.column_names = self.schema.names
        self.num_rows = self._file.metadata.num_rows
        self._kept: dict[str, pa.ChunkedArray] = {}

    def column(self, name: str) -> pa.ChunkedArray:
        if name in self._kept:
            return self._kept[name]
        column = _readable(lambda: self._file.read(columns=[name], use_threads=False).column(0), self.path)
        if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
            self._kept[name] = column
        return column


def read_schema_metadata(path: Path) -> dict[bytes, bytes] | None:
    """The schema metadata of a parquet file without reading its rows; None for a missing, empty
    or unreadable file (:func:`read_parquet` says what is wrong with it)."""
    if not path.is_file() or path.stat().st_size == 0:
        return None
    try:
        return pq.read_schema(path).metadata
    except (pa.ArrowInvalid, OSError):
        return None


def check_columns(table: pa.Table | ParquetColumns, needed: tuple[str, ...], path: Path, what: str) -> None:
    """Every column of ``needed`` must be in the table."""
    missing = [c for c in needed if c not in table.column_names]
    if missing:
        raise DataError(f"{what} table lacks column(s) {', '.join(missing)} (needs {', '.join(needed)})", path)


def check_finite(values: np.ndarray, name: str, path: Path, frame_ids: Sequence[str]) -> None:
    """Rows of ``values`` [N] or [N, D] must be finite; the error names the first bad row's frame."""
    if len(values) == 0:
        return
    bad = ~np.isfinite(values).reshape(len(values), -1).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise DataError(f"{int(bad.sum())} row(s) with NaN/inf {name} (first: row {first}, "
                        f"frame {frame_ids[first]})", path)


def check_labels(label: np.ndarray, path: Path) -> None:
    """Prediction labels must be WOD type codes of the detected classes."""
    bad = ~np.isin(label, CLASS_TYPES)
    if bad.any():
        raise DataError(
            f"unknown label {label[bad][0].item()!r} in {int(bad.sum())} row(s) "
            f"(labels are WOD type codes: 1 Vehicle, 2 Pedestrian, 4 Cyclist)",
            path,
        )


def _fill(out: np.ndarray, column: pa.ChunkedArray) -> None:
    """``out`` [N] = the column, chunk by chunk (each chunk read in place where Arrow can share it, so
    the one copy is ``out``'s, not a concatenation and then a cast)."""
    at = 0
    with np.errstate(over="ignore"):  # past a narrower dtype's range is inf, which the finite checks refuse
        for chunk in column.chunks:
            out[at:at + len(chunk)] = chunk.to_numpy(zero_copy_only=False)
            at += len(chunk)


def column_array(table: pa.Table | ParquetColumns, name: str, dtype: type | None = None) -> np.ndarray:
    """One column as a numpy array [N]: in ``dtype`` (a new array), else its own (copied where Arrow cannot
    share it)."""
    column = table.column(name)
    if dtype is None:
        return column.to_numpy(zero_copy_only=False)
    out = np.empty(len(column), dtype)
    _fill(out, column)
    return out


def box_array(table: pa.Table | ParquetColumns, dtype: type = np.float64) -> np.ndarray:
    """The box columns as one array [N, 7] (float64, or ``dtype``)."""
    out = np.empty((table.num_rows, len(BOX_COLUMNS)), dtype)
    for k, c in enumerate(BOX_COLUMNS):
        _fill(out[:, k], table.column(c))
    return out


def box_columns(box: np.ndarray) -> dict[str, pa.Array]:
    """Boxes [N, 7] -> the box columns, by name, in the boxes' dtype."""
    return {c: pa.array(box[:, i]) for i, c in enumerate(BOX_COLUMNS)}


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    """Write a parquet table (zstd, page checksums: a flipped byte fails the read) whole or not
    at all, creating the folder. Float columns are not dictionary-encoded: their values rarely
    repeat, and trying halved the write speed of a WOD-val eval's 1.2M predictions."""
    dictionary = [f.name for f in table.schema if not pa.types.is_floating(f.type)]
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True, use_dictionary=dictionary)


def write_ground_truth(table: pa.Table, frame_ids: list[str], path: str | Path) -> None:
    """Write a GT table with the frame list in its metadata (frames without objects included)."""
    meta = dict(table.schema.metadata or {})
    meta[FRAME_IDS_META] = json.dumps(list(frame_ids)).encode()
    write_parquet_atomic(table.replace_schema_metadata(meta), Path(path))


def listed_frame_ids(table: pa.Table | ParquetColumns) -> list[str]:
    """The frame ids a GT table lists in its metadata (empty without the key)."""
    meta = (table.schema.metadata or {}).get(FRAME_IDS_META)
    return json.loads(meta) if meta else []
