"""WOD v2 (parquet components) -> the same :class:`FrameData` as the v1 reader, with pyarrow alone.

A segment is the set of its component files (``<root>/<component>/<context name>.parquet``).
The ``lidar`` component is streamed one row group at a time, reading only the columns of the
returns asked for; the TOP pixel poses (``lidar_pose``) are read row group by row group beside
it, and the small components (calibration, vehicle pose, boxes) whole. Components join on the
frame key (``key.frame_timestamp_micros``, and ``key.laser_name`` for the lidar ones). A frame is
emitted once every lidar row of it has been read, so a worker holds about one row group of
``lidar`` and one of ``lidar_pose`` (plus a frame that spans two row groups). Points, their order
and the labels are those of the v1 reader for the same data.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from conquer.classes import KEPT_TYPES
from conquer.errors import DataError
from conquer.wod import v2_schema as v2
from conquer.wod.frame import FrameData
from conquer.wod.range_image import LaserCalibration, check_returns, concatenate, laser_points

TOP = 1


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
    """Equal types, list item names aside (writers name them item / element)."""
    if pa.types.is_fixed_size_list(a) or pa.types.is_fixed_size_list(b):
        return (pa.types.is_fixed_size_list(a) and pa.types.is_fixed_size_list(b) and a.list_size == b.list_size
                and _same_type(a.value_type, b.value_type))
    if pa.types.is_list(a) or pa.types.is_large_list(a):
        return (pa.types.is_list(b) or pa.types.is_large_list(b)) and _same_type(a.value_type, b.value_type)
    return a.equals(b)


def open_component(seg: V2Segment, component: str, columns: Sequence[str]) -> pq.ParquetFile:
    """The component's parquet file of ``seg``, its schema checked for ``columns``; DataError naming file and
    component when it is missing, unreadable or of another schema."""
    path = seg.file(component)
    if not path.is_file():
        raise DataError(f"segment {seg.name} has no {component} component file", path)
    try:
        f = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{component} component: not a readable parquet file ({str(exc).splitlines()[0]})",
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


def _read(f: pq.ParquetFile, component: str, path: Path, columns: Sequence[str], row_group: int | None = None
          ) -> pa.Table:
    try:
        if row_group is None:
            return f.read(columns=list(columns))
        return f.read_row_group(row_group, columns=list(columns))
    except (pa.ArrowException, OSError) as exc:  # truncated or damaged pages
        raise DataError(f"{component} component: unreadable ({str(exc).splitlines()[0]})", path) from None


def list_rows(column: pa.ChunkedArray | pa.Array, dtype) -> list[np.ndarray | None]:
    """A list column -> one numpy array per row (views into the column's buffer; None for nulls)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    valid = arr.is_valid().to_numpy(zero_copy_only=False)
    if pa.types.is_fixed_size_list(arr.type):  # its values hold a slot for every row, null ones too
        n = arr.type.list_size
        flat = arr.values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
        off = (arr.offset + np.arange(len(arr) + 1)) * n
    else:  # offsets index the un-sliced child values
        flat = arr.values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
        off = arr.offsets.to_numpy()
    return [flat[off[i]:off[i + 1]] if valid[i] else None for i in range(len(arr))]


def _images(table: pa.Table, component: str, ret: int, path: Path) -> list[np.ndarray | None]:
    """The range images (or pixel poses) of a lidar / lidar_pose table, one [H, W, C] array per row."""
    values = list_rows(table.column(v2.range_image_column(component, ret, "values")), np.float32)
    shapes = table.column(v2.range_image_column(component, ret, "shape")).to_pylist()
    out: list[np.ndarray | None] = []
    for v, shape in zip(values, shapes):
        if v is None or shape is None or len(v) == 0:
            out.append(None)
            continue
        if int(np.prod(shape)) != len(v):
            raise DataError(f"{v2.LIDAR if component == 'LiDARComponent' else v2.LIDAR_POSE} component: a range "
                            f"image of {len(v)} values for the shape {tuple(shape)}", path)
        out.append(v.reshape(shape))
    return out


def read_calibrations(seg: V2Segment) -> dict[int, LaserCalibration]:
    """The segment's lidar calibrations by laser name."""
    cols = [v2.LASER, v2.EXTRINSIC, v2.INCLINATION_MIN, v2.INCLINATION_MAX, v2.INCLINATION_VALUES]
    f = open_component(seg, v2.CALIBRATION, cols)
    t = _read(f, v2.CALIBRATION, seg.file(v2.CALIBRATION), cols)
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
    cols = [v2.TIMESTAMP, v2.WORLD_FROM_VEHICLE]
    f = open_component(seg, v2.VEHICLE_POSE, cols)
    t = _read(f, v2.VEHICLE_POSE, seg.file(v2.VEHICLE_POSE), cols)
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
    cols = [v2.TIMESTAMP, v2.OBJECT_ID, *[v2.box_column(c) for c in _BOX_COLS]]
    f = open_component(seg, v2.BOX, cols)
    t = _read(f, v2.BOX, seg.file(v2.BOX), cols)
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


@dataclass
class _Keys:
    """The frame keys of a lidar / lidar_pose file, per row, and where each row lies."""

    ts: np.ndarray  # [R] int64
    laser: np.ndarray  # [R] int
    row_group: np.ndarray  # [R]
    row: np.ndarray  # [R] index inside its row group
    segment: str | None


def _keys(f: pq.ParquetFile, component: str, path: Path) -> _Keys:
    t = _read(f, component, path, [v2.SEGMENT, v2.TIMESTAMP, v2.LASER])
    sizes = [f.metadata.row_group(i).num_rows for i in range(f.num_row_groups)]
    group = np.repeat(np.arange(len(sizes)), sizes)
    row = np.arange(len(group)) - np.repeat(np.cumsum([0, *sizes[:-1]]), sizes)
    names = t.column(v2.SEGMENT).unique().to_pylist()
    if len(names) > 1:
        raise DataError(f"{component} component: rows of {len(names)} segments in one file", path)
    return _Keys(t.column(v2.TIMESTAMP).to_numpy(), t.column(v2.LASER).to_numpy().astype(int), group, row,
                 names[0] if names else None)


class _PixelPoses:
    """TOP pixel poses by frame, read one ``lidar_pose`` row group at a time."""

    def __init__(self, seg: V2Segment):
        self.path = seg.file(v2.LIDAR_POSE)
        self.cols = [v2.range_image_column("LiDARPoseComponent", 1, p) for p in ("values", "shape")]
        self.file = open_component(seg, v2.LIDAR_POSE, [v2.SEGMENT, v2.TIMESTAMP, v2.LASER, *self.cols])
        k = _keys(self.file, v2.LIDAR_POSE, self.path)
        top = k.laser == TOP
        self.where = {int(t): (int(g), int(r)) for t, g, r in zip(k.ts[top], k.row_group[top], k.row[top])}
        self.group, self.images = -1, []

    def get(self, ts: int) -> np.ndarray:
        if ts not in self.where:
            raise DataError(f"frame {ts}: the TOP lidar has no row in the lidar_pose component", self.path)
        group, row = self.where[ts]
        if group != self.group:
            self.images = []  # the previous group's arrays go before the next is read
            t = _read(self.file, v2.LIDAR_POSE, self.path, self.cols, group)
            self.group, self.images = group, _images(t, "LiDARPoseComponent", 1, self.path)
        image = self.images[row]
        if image is None:
            raise DataError(f"frame {ts}: the TOP lidar's pixel pose is empty in the lidar_pose component", self.path)
        return image


def count_frames(seg: V2Segment) -> int:
    """Frames of a segment (distinct timestamps of its ``lidar`` component)."""
    f = open_component(seg, v2.LIDAR, [v2.TIMESTAMP])
    return len(np.unique(_read(f, v2.LIDAR, seg.file(v2.LIDAR), [v2.TIMESTAMP]).column(0).to_numpy()))


def _frame_order(k: _Keys) -> tuple[np.ndarray, np.ndarray]:
    """(frame timestamps in order of first appearance, the last row group holding a row of each)."""
    uniq, first, inverse = np.unique(k.ts, return_index=True, return_inverse=True)
    last = np.zeros(len(uniq), dtype=int)
    np.maximum.at(last, inverse, k.row_group)
    order = np.argsort(first, kind="stable")
    return uniq[order], last[order]


def _check_joins(seg: V2Segment, frames: np.ndarray, poses: dict, labels: dict | None) -> None:
    have = set(frames.tolist())
    lost = [t for t in frames.tolist() if t not in poses]
    if lost:
        raise DataError(f"{len(lost)} frame(s) of the lidar component (first: {lost[0]}) are not in the vehicle_pose "
                        "component: the components do not join", seg.file(v2.VEHICLE_POSE))
    for component, keys in ((v2.VEHICLE_POSE, poses), (v2.BOX, labels or {})):
        extra = sorted(set(keys) - have)
        if extra:
            raise DataError(f"{component} component: {len(extra)} frame(s) (first: {extra[0]}) are not in the lidar "
                            "component: the components do not join", seg.file(component))


def iter_frames(seg: V2Segment, returns: Sequence[int] = (1, 2), with_labels: bool = True, stride: int = 1
                ) -> Iterator[tuple[int, FrameData]]:
    """``(frame index, FrameData)`` of every ``stride``-th frame of a v2 segment, in file order.

    The points and labels are those :func:`conquer.wod.decode_frame` gives for the v1 Frame of
    the same data. Raises DataError (naming the file and the component) for a missing, damaged
    or foreign-schema component file, or components that do not join.
    """
    check_returns(returns)
    path = seg.file(v2.LIDAR)
    image_cols = [v2.range_image_column("LiDARComponent", r, p) for r in returns for p in ("values", "shape")]
    lidar = open_component(seg, v2.LIDAR, [v2.SEGMENT, v2.TIMESTAMP, v2.LASER, *image_cols])
    calibs, poses = read_calibrations(seg), read_vehicle_poses(seg)
    labels = read_labels(seg) if with_labels else None
    pixel_poses = _PixelPoses(seg)
    keys = _keys(lidar, v2.LIDAR, path)
    if keys.segment is not None and keys.segment != seg.name:
        raise DataError(f"lidar component: the file holds segment {keys.segment!r}, not {seg.name!r}", path)
    frames, last_group = _frame_order(keys)
    _check_joins(seg, frames, poses, labels)
    index = {int(t): i for i, t in enumerate(frames)}
    wanted = {t for t, i in index.items() if i % stride == 0}
    pending: dict[int, dict[tuple[int, int], np.ndarray | None]] = {}
    for group in range(lidar.num_row_groups):
        rows = np.flatnonzero(keys.row_group == group)
        if any(int(t) in wanted for t in keys.ts[rows]):
            t = _read(lidar, v2.LIDAR, path, image_cols, group)
            images = {r: _images(t, "LiDARComponent", r, path) for r in returns}
            for j in rows:
                ts = int(keys.ts[j])
                if ts in wanted:
                    for r in returns:
                        pending.setdefault(ts, {})[(r, int(keys.laser[j]))] = images[r][int(keys.row[j])]
        for ts in frames[last_group == group].tolist():
            if ts in wanted:
                frame_labels = labels.get(ts, empty_labels()) if labels is not None else empty_labels()
                yield index[ts], _frame(seg, ts, pending.pop(ts, {}), returns, calibs, poses[ts], pixel_poses,
                                        frame_labels)


def _frame(seg: V2Segment, ts: int, images: dict[tuple[int, int], np.ndarray | None], returns: Sequence[int],
           calibs: dict[int, LaserCalibration], pose: np.ndarray, pixel_poses: _PixelPoses,
           labels: dict[str, np.ndarray]) -> FrameData:
    """One frame's points (by return, then laser name, as the v1 reader) and labels."""
    parts = []
    for ret in returns:
        for laser in sorted({name for r, name in images if r == ret}):
            image = images[(ret, laser)]
            if image is None:
                continue
            if laser not in calibs:
                raise DataError(f"frame {ts}: laser {laser} has no row in the lidar_calibration component: the "
                                "components do not join", seg.file(v2.CALIBRATION))
            pixel_pose = pixel_poses.get(ts) if laser == TOP else None
            try:
                parts.append(laser_points(image, calibs[laser], ret, pixel_pose, pose))
            except ValueError as exc:
                raise DataError(f"lidar component: frame {ts}, laser {laser}, return {ret}: {exc}",
                                seg.file(v2.LIDAR)) from None
    points, nlz, lidar, ret_index = concatenate(parts)
    return FrameData(segment=seg.name, timestamp_micros=ts, pose=pose, points=points, nlz=nlz, lidar=lidar,
                     return_index=ret_index, labels=labels)
