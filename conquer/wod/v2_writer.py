"""v1 ``Frame`` protos -> a WOD v2 segment (one parquet file per component), for ``conquer synth --format v2``.

It writes what the official ``v2.perception.compat_v1`` extractors make of the same Frames,
with the official schema (:mod:`conquer.wod.v2_schema`): range images and the TOP pixel pose
uncompressed as ``values`` + ``shape``, the calibrations once per laser, one vehicle pose and
one stats row per frame, one box row per laser label (signs included). A reference test reads
our files with the official component classes. ``lidar`` and ``lidar_pose`` are streamed one
row group per frame; every file is written to a temp name and renamed when the segment is done.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from conquer.errors import DataError
from conquer.files import commit, temp_path
from conquer.wod import protos
from conquer.wod import v2_schema as v2
from conquer.wod.frame import decode_matrix_float


def _list_column(arrays: list[np.ndarray | None], value_type: pa.DataType) -> pa.Array:
    """Rows of a list column from numpy arrays (None -> null), without a Python loop over values."""
    sizes = np.array([0 if a is None else a.size for a in arrays], dtype=np.int32)
    offsets = pa.array(np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32))
    present = [a.reshape(-1) for a in arrays if a is not None]
    values = np.concatenate(present) if present else np.zeros(0)
    mask = pa.array([a is None for a in arrays])
    return pa.ListArray.from_arrays(offsets, pa.array(values, type=value_type), mask=mask)


def _shape_column(arrays: list[np.ndarray | None]) -> pa.Array:
    shapes = np.array([(0, 0, 0) if a is None else a.shape for a in arrays], dtype=np.int32).reshape(-1)
    mask = pa.array([a is None for a in arrays])
    return pa.FixedSizeListArray.from_arrays(pa.array(shapes), 3, mask=mask)


def _range_image_columns(component: str, ret: int, images: list[np.ndarray | None]) -> dict[str, pa.Array]:
    """The ``values`` and ``shape`` columns of return ``ret`` of a lidar / lidar_pose table."""
    return {v2.range_image_column(component, ret, "values"): _list_column(images, pa.float32()),
            v2.range_image_column(component, ret, "shape"): _shape_column(images)}


def _image(ri, field: str) -> np.ndarray | None:
    data = getattr(ri, field)
    return decode_matrix_float(data) if data else None


class V2SegmentWriter:
    """Write one segment's v2 component files under ``root`` from serialized v1 Frames, in order.

    Use as a context manager (files renamed into place on success, removed on error), or call
    :meth:`write` per frame and then :meth:`close` / :meth:`abort`.
    """

    def __init__(self, root: str | Path, name: str):
        self.root, self.name = Path(root), name
        self.paths = {c: self.root / c / f"{name}.parquet" for c in (*v2.REQUIRED, v2.STATS)}
        self._writers: dict[str, pq.ParquetWriter] = {}
        self._rows: dict[str, list[dict]] = {v2.VEHICLE_POSE: [], v2.BOX: [], v2.STATS: []}
        self._calibration: pa.Table | None = None

    def __enter__(self) -> V2SegmentWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _writer(self, component: str) -> pq.ParquetWriter:
        if component not in self._writers:
            path = self.paths[component]
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writers[component] = pq.ParquetWriter(temp_path(path), v2.SCHEMAS[component])
        return self._writers[component]

    def write(self, record: bytes) -> None:
        """Add one serialized v1 Frame of this segment."""
        frame = protos.Frame.FromString(record)
        if frame.context.name != self.name:
            raise DataError(f"frame of segment {frame.context.name!r} written to segment {self.name!r}")
        key = {v2.SEGMENT: self.name, v2.TIMESTAMP: int(frame.timestamp_micros)}
        if self._calibration is None:
            self._calibration = _calibration_table(frame, self.name)
        lasers = sorted(frame.lasers, key=lambda laser: laser.name)
        self._write_lidar(key, lasers)
        self._rows[v2.VEHICLE_POSE].append({**key, v2.WORLD_FROM_VEHICLE: list(frame.pose.transform)})
        self._rows[v2.BOX].extend({**key, **_box_row(label)} for label in frame.laser_labels)
        self._rows[v2.STATS].append({**key, **_stats_row(frame.context.stats)})

    def _write_lidar(self, key: dict, lasers: list) -> None:
        n = len(lasers)
        keys = {v2.SEGMENT: pa.array([key[v2.SEGMENT]] * n), v2.TIMESTAMP: pa.array([key[v2.TIMESTAMP]] * n,
                                                                                       pa.int64()),
                v2.LASER: pa.array([laser.name for laser in lasers], pa.int8())}
        cols = dict(keys)
        for ret, field in ((1, "ri_return1"), (2, "ri_return2")):
            images = [_image(getattr(laser, field), "range_image_compressed") for laser in lasers]
            cols.update(_range_image_columns(v2.LIDAR, ret, images))
        self._writer(v2.LIDAR).write_table(pa.table(cols, schema=v2.SCHEMAS[v2.LIDAR]))
        posed = [(i, _image(laser.ri_return1, "range_image_pose_compressed")) for i, laser in enumerate(lasers)]
        posed = [(i, p) for i, p in posed if p is not None]
        if posed:
            rows = pa.array([i for i, _ in posed])
            pose_cols = {k: v.take(rows) for k, v in keys.items()}
            pose_cols.update(_range_image_columns(v2.LIDAR_POSE, 1, [p for _, p in posed]))
            self._writer(v2.LIDAR_POSE).write_table(pa.table(pose_cols, schema=v2.SCHEMAS[v2.LIDAR_POSE]))

    def close(self) -> list[Path]:
        """Write the small components, rename every file into place; returns the paths."""
        if self._calibration is None:
            self.abort()
            raise DataError(f"segment {self.name}: no frames to write")
        self._writer(v2.LIDAR_POSE)  # a segment without a TOP pixel pose still has the (empty) component
        tables = {v2.CALIBRATION: self._calibration,
                  **{c: pa.Table.from_pylist(rows, schema=v2.SCHEMAS[c]) for c, rows in self._rows.items()}}
        for component, table in tables.items():
            self.paths[component].parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, temp_path(self.paths[component]))
        for w in self._writers.values():
            w.close()
        return [commit(temp_path(p), p) for p in self.paths.values()]

    def abort(self) -> None:
        """Remove every temp file of this segment."""
        for w in self._writers.values():
            try:
                w.close()
            except Exception:  # noqa: BLE001 - a writer that failed mid-write may not close; the file goes anyway
                pass
        for p in self.paths.values():
            temp_path(p).unlink(missing_ok=True)


def _calibration_table(frame, name: str) -> pa.Table:
    calibs = sorted(frame.context.laser_calibrations, key=lambda c: c.name)
    rows = [{v2.SEGMENT: name, v2.LASER: int(c.name), v2.EXTRINSIC: list(c.extrinsic.transform),
             v2.INCLINATION_MIN: c.beam_inclination_min, v2.INCLINATION_MAX: c.beam_inclination_max,
             v2.INCLINATION_VALUES: list(c.beam_inclinations) if c.beam_inclinations else None} for c in calibs]
    return pa.Table.from_pylist(rows, schema=v2.SCHEMAS[v2.CALIBRATION])


def _box_row(label) -> dict:
    """One laser label as the official extractor writes it (speed / acceleration / difficulty null when the
    label has no metadata / no difficulty level; a missing z of the metadata is 0)."""
    b, c = label.box, v2.box_column
    row = {v2.OBJECT_ID: label.id, c("box.center.x"): b.center_x, c("box.center.y"): b.center_y,
           c("box.center.z"): b.center_z, c("box.size.x"): b.length, c("box.size.y"): b.width,
           c("box.size.z"): b.height, c("box.heading"): b.heading, c("type"): int(label.type),
           c("num_lidar_points_in_box"): int(label.num_lidar_points_in_box),
           c("num_top_lidar_points_in_box"): int(label.num_top_lidar_points_in_box)}
    if label.HasField("metadata"):
        m = label.metadata
        for prefix, name in (("speed", "speed"), ("accel", "acceleration")):
            # A vector the label lacks stays null (the official extractor asserts on a half-filled
            # metadata; its v2 files carry absent vectors as nulls).
            if m.HasField(f"{prefix}_x") and m.HasField(f"{prefix}_y"):
                row.update({c(f"{name}.{axis}"): getattr(m, f"{prefix}_{axis}") for axis in "xyz"})
    if label.HasField("detection_difficulty_level") or label.HasField("tracking_difficulty_level"):
        row.update({c("difficulty_level.detection"): int(label.detection_difficulty_level),
                    c("difficulty_level.tracking"): int(label.tracking_difficulty_level)})
    return row


def _stats_row(stats) -> dict:
    """The frame's context stats; object counts null when there are none (as the official extractor writes)."""
    s = "[StatsComponent]"
    counts = list(stats.laser_object_counts)
    return {f"{s}.time_of_day": stats.time_of_day, f"{s}.location": stats.location, f"{s}.weather": stats.weather,
            f"{s}.lidar_object_counts.types": [int(o.type) for o in counts] or None,
            f"{s}.lidar_object_counts.counts": [int(o.count) for o in counts] or None,
            f"{s}.camera_object_counts.types": None, f"{s}.camera_object_counts.counts": None}
