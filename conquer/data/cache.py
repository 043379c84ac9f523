"""The parquet voxel cache: one file per WOD segment, one row per frame.

Layout of a prepared split ``OUT/<split>/``::

    <segment>.parquet       one row per frame (schema below), zstd, a row group per frame
    _manifest.json          shards, frame counts, sha256 checksums, voxel config, stride
    _gt_database/           (train only) object points for GT-Aug, see gt_database.py

The ``_`` prefixes keep the folder a parquet dataset of the shards alone (conquer.data.layout).

Columns (``list<...>`` holds one entry per point / voxel / object of the frame):

=================  =====================================  ===================================
column             type                                   meaning
=================  =====================================  ===================================
frame_id           string                                 ``<segment>/<timestamp_micros>``
segment            string                                 WOD context name
timestamp_micros   int64
pose               fixed_size_list<float64>[16]           vehicle -> world, row major
points             list<struct<x, y, z, intensity,        intensity raw
                   elongation: float32>>
point_nlz          list<bool>                             point in a no-label zone
voxel_coords       list<struct<z, y, x: int32>>           voxel index
voxel_features     list<struct<x, y, z, intensity,        mean of the voxel's kept points
                   elongation: float32>>
voxel_num_points   list<int32>                            points averaged per voxel
gt_boxes           list<fixed_size_list<float32>[7]>      x, y, z, length, width, height, heading
gt_label           list<int8>                             WOD type code (1, 2, 4)
gt_num_points      list<int32>                            num_lidar_points_in_box
gt_difficulty      list<int8>                             raw detection_difficulty_level
gt_id              list<string>                           object id
gt_speed           list<fixed_size_list<float32>[2]>      speed_x, speed_y
=================  =====================================  ===================================

Points and voxels are structs of named fields: parquet stores each field as a column of its
own, which compresses and reads better than the interleaved rows of a fixed-size list (measured
on a full-resolution frame: 6.10 -> 5.38 MiB, the points read 30 % faster).

The ``gt_*`` columns are absent in a ``test`` split. File metadata holds the schema
version, the voxel config (and its fingerprint), the frame stride and the split; a
reader refuses a cache whose schema version or voxel fingerprint differ from what it
expects, with a message saying how to rebuild.

Over 400 lines because the schema, its tables and its reader are one format: kept together,
a column cannot change on one side only (the file writer, encodings and checksums, is
:mod:`conquer.data.shard_writer`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from conquer.box_table import BOX_COLUMNS
from conquer.config import VoxelConfig
from conquer.data.layout import MANIFEST, MANIFEST_GLOB, SCHEMA_VERSION, is_legacy_split_dir
from conquer.errors import CacheMismatchError, ConquerError, DataError, first_line

META_PREFIX = b"conquer."

_F32, _F64, _I32 = pa.float32(), pa.float64(), pa.int32()


def _lst(inner: pa.DataType, n: int | None = None) -> pa.DataType:
    return pa.list_(pa.list_(inner, n)) if n else pa.list_(inner)


#: The fields of a point (and of a voxel's mean features), and of a voxel's coordinates.
POINT_FIELDS = ("x", "y", "z", "intensity", "elongation")
VOXEL_INDEX_FIELDS = ("z", "y", "x")


def _structs(names: tuple[str, ...], dtype: pa.DataType) -> pa.DataType:
    return pa.list_(pa.struct([(n, dtype) for n in names]))


def frame_schema(with_labels: bool) -> pa.Schema:
    """Arrow schema of one cache row (a frame)."""
    fields = [
        ("frame_id", pa.string()),
        ("segment", pa.string()),
        ("timestamp_micros", pa.int64()),
        ("pose", pa.list_(_F64, 16)),
        ("points", _structs(POINT_FIELDS, _F32)),
        ("point_nlz", pa.list_(pa.bool_())),
        ("voxel_coords", _structs(VOXEL_INDEX_FIELDS, _I32)),
        ("voxel_features", _structs(POINT_FIELDS, _F32)),
        ("voxel_num_points", pa.list_(_I32)),
    ]
    if with_labels:
        fields += [
            ("gt_boxes", _lst(_F32, 7)),
            ("gt_label", pa.list_(pa.int8())),
            ("gt_num_points", pa.list_(_I32)),
            ("gt_difficulty", pa.list_(pa.int8())),
            ("gt_id", pa.list_(pa.string())),
            ("gt_speed", _lst(_F32, 2)),
        ]
    return pa.schema(fields)


@functools.cache
def _numpy_dtype(dtype: pa.DataType) -> np.dtype:
    # Not dtype.to_pandas_dtype(): newer pyarrow needs pandas for it.
    return pa.array([], type=dtype).to_numpy(zero_copy_only=False).dtype


def _fixed_rows(array: np.ndarray, dtype: pa.DataType, width: int) -> pa.Array:
    """[K, width] numpy -> one list<fixed_size_list> value (zero-copy where possible)."""
    flat = pa.array(np.ascontiguousarray(array, dtype=_numpy_dtype(dtype)).reshape(-1), type=dtype)
    return pa.FixedSizeListArray.from_arrays(flat, width)


def _struct_rows(array: np.ndarray, names: tuple[str, ...], dtype: pa.DataType) -> pa.Array:
    """[K, len(names)] numpy -> a struct array, a field per column."""
    np_dtype = _numpy_dtype(dtype)
    return pa.StructArray.from_arrays([pa.array(np.ascontiguousarray(array[:, i], dtype=np_dtype), type=dtype)
                                       for i in range(len(names))], names=list(names))


def _one(values: pa.Array) -> pa.Array:
    """Wrap ``values`` as a single list value (one row)."""
    return pa.ListArray.from_arrays(pa.array([0, len(values)], pa.int32()), values)


def frame_table(frame: dict, with_labels: bool) -> pa.Table:
    """One frame (a dict of numpy arrays, see :func:`conquer.data.prepare.build_frame`) -> 1-row table."""
    cols = {
        "frame_id": pa.array([frame["frame_id"]]),
        "segment": pa.array([frame["segment"]]),
        "timestamp_micros": pa.array([frame["timestamp_micros"]], pa.int64()),
        "pose": pa.FixedSizeListArray.from_arrays(pa.array(frame["pose"].reshape(-1), _F64), 16),
        "points": _one(_struct_rows(frame["points"], POINT_FIELDS, _F32)),
        "point_nlz": _one(pa.array(frame["point_nlz"], pa.bool_())),
        "voxel_coords": _one(_struct_rows(frame["voxel_coords"], VOXEL_INDEX_FIELDS, _I32)),
        "voxel_features": _one(_struct_rows(frame["voxel_features"], POINT_FIELDS, _F32)),
        "voxel_num_points": _one(pa.array(frame["voxel_num_points"], _I32)),
    }
    if with_labels:
        cols.update(
            {
                "gt_boxes": _one(_fixed_rows(frame["gt_boxes"], _F32, 7)),
                "gt_label": _one(pa.array(frame["gt_label"], pa.int8())),
                "gt_num_points": _one(pa.array(frame["gt_num_points"], _I32)),
                "gt_difficulty": _one(pa.array(frame["gt_difficulty"], pa.int8())),
                "gt_id": _one(pa.array(list(frame["gt_id"]), pa.string())),
                "gt_speed": _one(_fixed_rows(frame["gt_speed"], _F32, 2)),
            }
        )
    return pa.Table.from_pydict(cols, schema=frame_schema(with_labels))


def file_metadata(voxel: VoxelConfig, split: str, frame_stride: int, source: str) -> dict[bytes, bytes]:
    """Key-value metadata stored in every cache file."""
    meta = {
        "schema_version": str(SCHEMA_VERSION),
        "voxel_fingerprint": voxel.fingerprint(),
        "voxel_config": json.dumps(dataclasses.asdict(voxel), sort_keys=True),
        "split": split,
        "frame_stride": str(frame_stride),
        "source": source,
    }
    return {META_PREFIX + k.encode(): v.encode() for k, v in meta.items()}


def read_file_metadata(path: str | Path) -> dict[str, str]:
    """The ``conquer.*`` key-value metadata of a cache file."""
    raw = pq.read_metadata(path).metadata or {}
    return {k[len(META_PREFIX) :].decode(): v.decode() for k, v in raw.items() if k.startswith(META_PREFIX)}


#: Whether reads verify each page's CRC32 (benchmarks/cache_read.py measures the cost).
VERIFY_PAGES = True


@contextmanager
def damaged_shard(path: Path) -> Iterator[None]:
    """A read of a cache shard that fails on its bytes (a page checksum, a torn or truncated
    file) becomes a :class:`DataError` naming the shard and the fix."""
    try:
        yield
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"cache shard is damaged ({type(exc).__name__}: {first_line(exc)}); re-run `conquer "
                        "prepare` on the split: it re-does a shard whose sha256 no longer matches its manifest",
                        path) from None


def read_manifests(split_dir: Path) -> list[dict]:
    """All manifests of a split folder (``_manifest.json`` and ``_manifest-shard*.json``)."""
    out = []
    for path in sorted(split_dir.glob(MANIFEST_GLOB)):
        try:
            out.append(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:  # ValueError: bad JSON or bytes that are not UTF-8
            raise DataError(f"unreadable manifest ({exc.__class__.__name__})", path) from None
    return out


@dataclass
class CachedFrame:
    """One frame read back from the cache (numpy arrays; ``labels`` is None for test splits; the
    points or the voxels are None where the read left them out, see :meth:`CacheSplit.read_frame`)."""

    frame_id: str
    pose: np.ndarray  # [4, 4]
    points: np.ndarray | None  # [N, 5] float32
    point_nlz: np.ndarray | None  # [N] bool
    voxel_coords: np.ndarray | None  # [V, 3] int32 (z, y, x)
    voxel_features: np.ndarray | None  # [V, 5] float32
    voxel_num_points: np.ndarray | None  # [V] int32
    labels: dict[str, np.ndarray] | None  # boxes [M, 7], label, num_points, difficulty, id, speed


#: The columns of the points, and of the voxels: each consumer reads one of the two (augmented
#: training and ``show`` the points, inference and training without augmentation the voxels), and
#: skipping the other measured 1.3x (voxels skipped) to 3.4x (points skipped) faster reads.
POINT_COLUMNS = ("points", "point_nlz")
VOXEL_COLUMNS = ("voxel_coords", "voxel_features", "voxel_num_points")


def _fixed_to_numpy(col: pa.ListArray | pa.ChunkedArray, width: int, dtype) -> np.ndarray:
    """A list<fixed_size_list[width]> (or list<scalar> for width 1) column -> numpy [K, width] / [K]."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    values = col.flatten()
    if width > 1:
        values = values.flatten()
    arr = values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    return arr.reshape(-1, width) if width > 1 else arr


def _structs_to_numpy(col: pa.ListArray | pa.ChunkedArray, dtype) -> np.ndarray:
    """A list<struct> column (one row) -> numpy [K, fields]."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    values = col.flatten()
    out = np.empty((len(values), values.type.num_fields), dtype)
    for i in range(values.type.num_fields):
        out[:, i] = values.field(i).to_numpy(zero_copy_only=False)
    return out


def _row_to_frame(table: pa.Table) -> CachedFrame:
    """A one-row table -> :class:`CachedFrame`."""
    names = set(table.column_names)

    def fixed(name: str, width: int, dtype) -> np.ndarray | None:
        return _fixed_to_numpy(table.column(name), width, dtype) if name in names else None

    def structs(name: str, dtype) -> np.ndarray | None:
        return _structs_to_numpy(table.column(name), dtype) if name in names else None

    labels = None
    if "gt_boxes" in names:
        labels = {
            "boxes": fixed("gt_boxes", 7, np.float32),
            "label": fixed("gt_label", 1, np.int64),
            "num_points": fixed("gt_num_points", 1, np.int64),
            "difficulty": fixed("gt_difficulty", 1, np.int64),
            "id": np.asarray(table.column("gt_id").combine_chunks().flatten().to_pylist(), dtype=object),
            "speed": fixed("gt_speed", 2, np.float32),
        }
    return CachedFrame(
        frame_id=table.column("frame_id")[0].as_py(),
        pose=np.asarray(table.column("pose")[0].as_py(), dtype=np.float64).reshape(4, 4),
        points=structs("points", np.float32),
        point_nlz=fixed("point_nlz", 1, bool),
        voxel_coords=structs("voxel_coords", np.int32),
        voxel_features=structs("voxel_features", np.float32),
        voxel_num_points=fixed("voxel_num_points", 1, np.int32),
        labels=labels,
    )


class CacheSplit:
    """Read API of a prepared split folder.

    ``CacheSplit(path, expect=voxel_cfg)`` checks schema version and voxel fingerprint
    (refusing a mismatch with how to rebuild); ``frame_ids`` lists frames in segment then
    time order; ``read_frame(i)`` / ``read_frame(frame_id)`` read one frame with random
    access (one parquet row group); ``iter_frames()`` streams them all;
    ``labels_table()`` gives every frame's labels as one Arrow table (for evaluation).
    """

    def __init__(self, path: str | Path, expect: VoxelConfig | None = None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise ConquerError(f"cache split not found: {self.path} (run `conquer prepare` first)")
        if is_legacy_split_dir(self.path):
            raise CacheMismatchError(f"{self.path} was prepared by an older conquer (cache schema 1: manifest.json "
                                     "beside the shards); rebuild it: conquer prepare ... --overwrite")
        manifests = read_manifests(self.path)
        if not manifests:
            raise ConquerError(f"{self.path} is not a prepared cache split (no {MANIFEST}; run `conquer prepare`)")
        first = manifests[0]
        for m in manifests:
            if m.get("schema_version") != SCHEMA_VERSION:
                raise CacheMismatchError(
                    f"{self.path}: cache schema version {m.get('schema_version')} != {SCHEMA_VERSION} of this "
                    "conquer; rebuild it with `conquer prepare ... --overwrite`"
                )
            if m.get("voxel_fingerprint") != first.get("voxel_fingerprint"):
                raise CacheMismatchError(f"{self.path}: its manifests disagree on the voxel config; rebuild it")
        self.manifest = first
        self.voxel_config = VoxelConfig(**{k: tuple(v) if isinstance(v, list) else v
                                           for k, v in first["voxel_config"].items()})
        if expect is not None and expect.fingerprint() != first["voxel_fingerprint"]:
            raise CacheMismatchError(
                f"{self.path} was prepared with voxel config {first['voxel_fingerprint']} "
                f"({_describe(self.voxel_config)}), but this config needs {expect.fingerprint()} "
                f"({_describe(expect)}); rebuild it: conquer prepare SRC {self.path.parent} --split "
                f"{first.get('split', '?')} --config YOUR_CONFIG --overwrite"
            )
        self.split = first.get("split")
        self.frame_stride = first.get("frame_stride", 1)
        self.has_labels = self.split != "test"
        shards: dict[str, dict] = {}
        for m in manifests:
            shards.update(m.get("shards", {}))
        self.shards = dict(sorted(shards.items()))
        self._index: list[tuple[Path, int]] = []
        self.frame_ids: list[str] = []
        for entry in self.shards.values():
            file = self.path / entry["file"]
            if not file.exists():
                raise DataError("cache shard listed in the manifest is missing; re-run `conquer prepare`", file)
            ids = entry.get("frame_ids") or pq.read_table(file, columns=["frame_id"]).column(0).to_pylist()
            self.frame_ids.extend(ids)
            self._index.extend((file, i) for i in range(len(ids)))
        self._by_id = {fid: i for i, fid in enumerate(self.frame_ids)}
        self._files: dict[Path, pq.ParquetFile] = {}

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _file(self, path: Path) -> pq.ParquetFile:
        f = self._files.get(path)
        if f is None:
            with damaged_shard(path):
                f = self._files[path] = pq.ParquetFile(path, page_checksum_verification=VERIFY_PAGES)
        return f

    def read_frame(self, key: int | str, points: bool = True, voxels: bool = True) -> CachedFrame:
        """Read one frame by index or frame id; ``points`` / ``voxels`` False leave those columns unread
        (None in the frame)."""
        index = self._by_id[key] if isinstance(key, str) else key
        path, row = self._index[index]
        pf = self._file(path)
        skip = (() if points else POINT_COLUMNS) + (() if voxels else VOXEL_COLUMNS)
        columns = [n for n in pf.schema_arrow.names if n not in skip] if skip else None
        # Row groups hold one frame each by default; handle several by offset.
        start = 0
        for g in range(pf.num_row_groups):
            n = pf.metadata.row_group(g).num_rows
            if row < start + n:
                with damaged_shard(path):
                    table = pf.read_row_group(g, columns=columns).slice(row - start, 1)
                return _row_to_frame(table)
            start += n
        raise IndexError(index)

    def iter_frames(self) -> Iterator[CachedFrame]:
        """All frames, streamed shard by shard."""
        for i in range(len(self)):
            yield self.read_frame(i)

    def labels_table(self) -> pa.Table:
        """One row per ground-truth object of the split: frame_id, box columns, label, num_points, difficulty, id."""
        if not self.has_labels:
            raise ConquerError(f"{self.path} is a test split: it has no labels")
        cols = ["frame_id", "gt_boxes", "gt_label", "gt_num_points", "gt_difficulty", "gt_id"]
        parts = []
        for entry in self.shards.values():
            t = pq.read_table(self.path / entry["file"], columns=cols)
            counts = pc.list_value_length(t.column("gt_label")).to_numpy(zero_copy_only=False)
            frame_ids = np.repeat(np.asarray(t.column("frame_id").to_pylist(), dtype=object), counts)
            boxes = _fixed_to_numpy(t.column("gt_boxes"), 7, np.float32)
            parts.append(
                pa.table(
                    {
                        "frame_id": pa.array(frame_ids.tolist(), pa.string()),
                        **{name: pa.array(boxes[:, i]) for i, name in enumerate(BOX_COLUMNS)},
                        "label": pa.array(_fixed_to_numpy(t.column("gt_label"), 1, np.int64)),
                        "num_points": pa.array(_fixed_to_numpy(t.column("gt_num_points"), 1, np.int64)),
                        "difficulty": pa.array(_fixed_to_numpy(t.column("gt_difficulty"), 1, np.int64)),
                        "id": t.column("gt_id").combine_chunks().flatten(),
                    }
                )
            )
        return pa.concat_tables(parts) if parts else pa.table({})


def _describe(v: VoxelConfig) -> str:
    return (
        f"range {list(v.point_cloud_range)}, voxel {list(v.voxel_size)}, "
        f"max {v.max_points_per_voxel} pts/voxel, returns {list(v.returns)}, intensity {v.intensity_transform}"
    )
