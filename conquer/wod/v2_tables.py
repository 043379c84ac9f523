"""The tables of a WOD v2 segment: finding segments, opening component files with their schema
checked, list columns as numpy, and the small components (calibrations, vehicle poses, boxes).

Every failure is a :class:`DataError` naming the file and the component.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from conquer.classes import KEPT_TYPES
from conquer.errors import DataError, first_line
from conquer.wod import v2_schema as v2
from conquer.wod.range_image import LaserCalibration


@dataclass(frozen=True)
class V2Segment:
    """One segment of a v2 root: its context name and component files."""

    root: Path
    name: str

    def file(self, component: str) -> Path:
        return self.root / component / f"{self.name}.parquet"

    def files(self, with_labels: bool = True) -> dict[str, Path]:
        """The component files prepare reads (``lidar_box`` only with labels)."""
        return {c: self.file(c) for c in v2.REQUIRED if with_labels or c != v2.BOX}


def is_v2_root(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding v2 component folders with parquet files."""
    path = Path(path)
    return path.is_dir() and any((path / t).is_dir() and any((path / t).glob("*.parquet")) for t in v2.ALL_TAGS)


def find_v2_segments(root: str | Path, with_labels: bool = True) -> list[V2Segment]:
    """The segments of a v2 root (every context name any required component has), sorted.

    A missing component folder is an error for the whole root; a segment missing from one
    component is found when that segment is read (so ``--skip-corrupt`` can skip it alone).
    """
    root = Path(root)
    needed = [c for c in v2.REQUIRED if with_labels or c != v2.BOX]
    missing = [c for c in needed if not (root / c).is_dir()]
    if missing:
        raise DataError(f"WOD v2 root without the component folder(s) {', '.join(m + '/' for m in missing)} "
                        f"(conquer prepare reads {', '.join(needed)})", root)
    names = sorted({p.stem for c in needed for p in (root / c).glob("*.parquet") if not p.name.startswith(".")})
    if not names:
        raise DataError("WOD v2 root without segment files (<component>/<context name>.parquet)", root)
    return [V2Segment(root, n) for n in names]


def _same_type(a: pa.DataType, b: pa.DataType) -> bool:
    """Equal types, up to what other writers vary and pyarrow reads alike: list item names (item /
    element), large vs plain strings and lists, dictionary-encoded strings."""
    if pa.types.is_dictionary(a):
        return _same_type(a.value_type, b)
    if pa.types.is_large_string(a) or pa.types.is_string(a):
        return pa.types.is_string(b) or pa.types.is_large_string(b)
    if pa.types.is_fixed_size_list(a) or pa.types.is_fixed_size_list(b):
        return (pa.types.is_fixed_size_list(a) and pa.types.is_fixed_size_list(b) and a.list_size == b.list_size
                and _same_type(a.value_type, b.value_type))
    if pa.types.is_list(a) or pa.types.is_large_list(a):
        return (pa.types.is_list(b) or pa.types.is_large_list(b)) and _same_type(a.value_type, b.value_type)
    return a.equals(b)


#: Bytes of a column chunk read at a time when streaming: without it pyarrow loads each column
#: chunk whole, and a WOD v2 lidar file may be one row group (the whole segment, GBs).
STREAM_BUFFER = 1 << 20


def open_component(seg: V2Segment, component: str, columns: Sequence[str], streaming: bool = False
                   ) -> pq.ParquetFile:
    """The component's parquet file of ``seg``, its schema checked for ``columns``; DataError naming file and
    component when it is missing, unreadable or of another schema. ``streaming``: for ``iter_batches``
    that decodes page by page instead of whole row groups."""
    path = seg.file(component)
    if not path.is_file():
        raise DataError(f"segment {seg.name} has no {component} component file", path)
    try:
        f = pq.ParquetFile(path, pre_buffer=False, buffer_size=STREAM_BUFFER) if streaming else pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{component} component: not a readable parquet file ({first_line(exc)})",
                        path) from None
    schema = f.schema_arrow
    expected = v2.SCHEMAS[component]
    for col in columns:
        if col not in schema.names:
            raise DataError(f"{component} component: no column {col!r} (not the WOD v2 schema)", path)
        if not _same_type(schema.field(col).type, expected.field(col).type):
            raise DataError(f"{component} component: column {col!r} is {schema.field(col).type}, "
                            f"the WOD v2 schema has {expected.field(col).type}", path)
    return f


@contextmanager
def damaged_as_data_error(component: str, path: Path) -> Iterator[None]:
    """Turn pyarrow's errors on truncated or damaged pages into one DataError naming file and component."""
    try:
        yield
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{component} component: unreadable ({first_line(exc)})", path) from None


def read_component(seg: V2Segment, component: str, columns: Sequence[str]) -> pa.Table:
    """``columns`` of a (small) component file of ``seg``, whole, checked as :func:`open_component` does."""
    f = open_component(seg, component, columns)
    with damaged_as_data_error(component, seg.file(component)):
        return f.read(columns=list(columns))


def list_rows(column: pa.ChunkedArray | pa.Array, dtype) -> list[np.ndarray | None]:
    """A list column -> one numpy array per row (views into the column's buffer; None for nulls)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    valid = arr.is_valid().to_numpy(zero_copy_only=False)
    flat = arr.values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    if pa.types.is_fixed_size_list(arr.type):  # its values hold a slot for every row, null ones too
        off = (arr.offset + np.arange(len(arr) + 1)) * arr.type.list_size
    else:  # offsets index the un-sliced child values
        off = arr.offsets.to_numpy()
    return [flat[off[i]:off[i + 1]] if valid[i] else None for i in range(len(arr))]


def images(table: pa.Table | pa.RecordBatch, component: str, ret: int, path: Path) -> list[np.ndarray | None]:
    """The range images (or pixel poses) of return ``ret`` of a ``lidar`` / ``lidar_pose`` table, one
    [H, W, C] array per row."""
    values = list_rows(table.column(v2.range_image_column(component, ret, "values")), np.float32)
    shapes = table.column(v2.range_image_column(component, ret, "shape")).to_pylist()
    out: list[np.ndarray | None] = []
    for v, shape in zip(values, shapes):
        if v is None or shape is None or len(v) == 0:
            out.append(None)
            continue
        if int(np.prod(shape)) != len(v):
            raise DataError(f"{component} component: a range image of {len(v)} values for the shape "
                            f"{tuple(shape)}", path)
        out.append(v.reshape(shape))
    return out


def read_calibrations(seg: V2Segment) -> dict[int, LaserCalibration]:
    """The segment's lidar calibrations by laser name."""
    t = read_component(seg, v2.CALIBRATION, [v2.LASER, v2.EXTRINSIC, v2.INCLINATION_MIN, v2.INCLINATION_MAX,
                                             v2.INCLINATION_VALUES])
    extrinsics = list_rows(t.column(v2.EXTRINSIC), np.float64)
    values = list_rows(t.column(v2.INCLINATION_VALUES), np.float64)
    out = {}
    for i, name in enumerate(t.column(v2.LASER).to_pylist()):
        if extrinsics[i] is None or len(extrinsics[i]) != 16:
            raise DataError(f"{v2.CALIBRATION} component: laser {name} has no extrinsic", seg.file(v2.CALIBRATION))
        lo, hi = t.column(v2.INCLINATION_MIN)[i].as_py(), t.column(v2.INCLINATION_MAX)[i].as_py()
        out[int(name)] = LaserCalibration(int(name), extrinsics[i].reshape(4, 4), values[i] if values[i] is not None
                                          and len(values[i]) else None, float(lo or 0.0), float(hi or 0.0))
    return out


def read_vehicle_poses(seg: V2Segment) -> dict[int, np.ndarray]:
    """World-from-vehicle [4, 4] of every frame, by timestamp."""
    t = read_component(seg, v2.VEHICLE_POSE, [v2.TIMESTAMP, v2.WORLD_FROM_VEHICLE])
    poses = list_rows(t.column(v2.WORLD_FROM_VEHICLE), np.float64)
    out = {}
    for ts, pose in zip(t.column(v2.TIMESTAMP).to_numpy(), poses):
        if pose is None or len(pose) != 16:
            raise DataError(f"{v2.VEHICLE_POSE} component: frame {ts} has no 4x4 transform", seg.file(v2.VEHICLE_POSE))
        out[int(ts)] = pose.reshape(4, 4)
    return out


_BOX_COLS = ["box.center.x", "box.center.y", "box.center.z", "box.size.x", "box.size.y", "box.size.z",
             "box.heading", "type", "num_lidar_points_in_box", "difficulty_level.detection", "speed.x", "speed.y"]


def _filled(t: pa.Table, name: str, dtype) -> np.ndarray:
    """A column as numpy, nulls (a v1 label without that field) as 0."""
    return t.column(name).fill_null(0).to_numpy().astype(dtype, copy=False)


def read_labels(seg: V2Segment) -> dict[int, dict[str, np.ndarray]]:
    """The kept laser labels (Vehicle, Pedestrian, Cyclist) of every frame, by timestamp, in row order;
    the arrays of :func:`conquer.wod.frame_labels`."""
    t = read_component(seg, v2.BOX, [v2.TIMESTAMP, v2.OBJECT_ID, *[v2.box_column(c) for c in _BOX_COLS]])
    col = {c: v2.box_column(c) for c in _BOX_COLS}
    types = _filled(t, col["type"], np.int64)
    keep = np.isin(types, sorted(KEPT_TYPES))
    ts = t.column(v2.TIMESTAMP).to_numpy()[keep]
    boxes = np.stack([_filled(t, col[c], np.float64) for c in _BOX_COLS[:7]], axis=1)[keep]
    arrays = {"boxes": boxes, "label": types[keep],
              "num_points": _filled(t, col["num_lidar_points_in_box"], np.int64)[keep],
              "difficulty": _filled(t, col["difficulty_level.detection"], np.int64)[keep],
              "id": np.array(t.column(v2.OBJECT_ID).to_pylist(), dtype=object)[keep],
              "speed": np.stack([_filled(t, col["speed.x"], np.float64), _filled(t, col["speed.y"], np.float64)],
                                axis=1)[keep]}
    order = np.argsort(ts, kind="stable")
    uniq, starts = np.unique(ts[order], return_index=True)
    bounds = [*starts[1:], len(order)]
    return {int(u): {k: v[order[s:e]] for k, v in arrays.items()} for u, s, e in zip(uniq, starts, bounds)}


def empty_labels() -> dict[str, np.ndarray]:
    """The label arrays of a frame without labels."""
    return {"boxes": np.zeros((0, 7)), "label": np.zeros(0, np.int64), "num_points": np.zeros(0, np.int64),
            "difficulty": np.zeros(0, np.int64), "id": np.zeros(0, dtype=object), "speed": np.zeros((0, 2))}


