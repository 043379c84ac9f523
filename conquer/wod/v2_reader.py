"""WOD v2 (parquet components) -> the same :class:`FrameData` as the v1 reader, with pyarrow alone.

A segment is the set of its component files (``<root>/<component>/<context name>.parquet``).
Components join on the frame key (``key.frame_timestamp_micros``, plus ``key.laser_name`` for the
lidar ones). The small ones (calibration, vehicle pose, boxes) are read whole; ``lidar`` and
``lidar_pose`` are streamed a few rows at a time (page by page, whatever their row groups: a WOD
v2 file may be one row group per segment), reading only the columns of the returns asked for.
A frame is emitted, in timestamp order, once all its lidar rows have been read, and a TOP pixel
pose is kept only until its frame is built. So a worker holds a few rows of each file plus the
frames the files' row order keeps open: about one frame for files written frame by frame in
time order, as the official extractors write them; more for files in another order (official v2
files need not order their components alike). Points, their order and the labels are those of
the v1 reader for the same data.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from conquer.errors import DataError
from conquer.wod import protos
from conquer.wod import v2_schema as v2
from conquer.wod.frame import FrameData
from conquer.wod.range_image import LaserCalibration, LaserImage, check_returns, point_cloud
from conquer.wod.v2_tables import (
    V2Segment,
    damaged_as_data_error,
    empty_labels,
    find_v2_segments,
    images,
    is_v2_root,
    open_component,
    read_calibrations,
    read_component,
    read_labels,
    read_vehicle_poses,
)

__all__ = ["V2Segment", "count_frames", "find_v2_segments", "is_v2_root", "iter_frames", "iter_labels"]

#: Rows decoded at a time: a lidar row is one lidar's range images (TOP: ~5 MB at full resolution);
#: one at a time measured fastest and smallest (peak RSS 224 MiB reading a full-resolution segment,
#: against 455 MiB at 10 rows).
BATCH_ROWS = 1

Row = tuple[int, int, dict[int, np.ndarray | None]]  # timestamp, laser, image by return


def _rows(seg: V2Segment, component: str, returns: Sequence[int]) -> Iterator[Row]:
    """``(timestamp, laser, {return: [H, W, C] or None})`` of every row of a lidar / lidar_pose file, streamed."""
    path = seg.file(component)
    cols = [v2.range_image_column(component, r, p) for r in returns for p in ("values", "shape")]
    f = open_component(seg, component, [v2.SEGMENT, v2.TIMESTAMP, v2.LASER, *cols], streaming=True)
    with damaged_as_data_error(component, path):
        for batch in f.iter_batches(batch_size=BATCH_ROWS, columns=[v2.TIMESTAMP, v2.LASER, *cols],
                                    use_threads=False):
            per_return = {r: images(batch, component, r, path) for r in returns}
            for j, (ts, laser) in enumerate(zip(batch.column(0).to_pylist(), batch.column(1).to_pylist())):
                yield int(ts), int(laser), {r: per_return[r][j] for r in returns}


def _frame_keys(seg: V2Segment) -> tuple[np.ndarray, np.ndarray]:
    """(the frame timestamps of the lidar component, sorted; the lidar rows of each)."""
    path = seg.file(v2.LIDAR)
    t = read_component(seg, v2.LIDAR, [v2.SEGMENT, v2.TIMESTAMP, v2.LASER])
    names = t.column(v2.SEGMENT).unique().to_pylist()
    if len(names) > 1 or (names and names[0] != seg.name):
        raise DataError(f"lidar component: the file holds segment(s) {', '.join(map(repr, names))}, not only "
                        f"{seg.name!r}", path)
    return np.unique(t.column(v2.TIMESTAMP).to_numpy(), return_counts=True)


def count_frames(seg: V2Segment) -> int:
    """Frames of a segment (distinct timestamps of its ``lidar`` component)."""
    return len(_frame_keys(seg)[0])


class _PixelPoses:
    """TOP pixel poses by frame, from the streamed ``lidar_pose`` rows; a pose read ahead of its
    frame waits in ``ahead`` (only those of the frames to build)."""

    def __init__(self, seg: V2Segment, wanted: set[int]):
        self.path = seg.file(v2.LIDAR_POSE)
        self.rows = _rows(seg, v2.LIDAR_POSE, (1,))
        self.wanted = wanted
        self.ahead: dict[int, np.ndarray | None] = {}

    def get(self, ts: int) -> np.ndarray:
        if ts not in self.ahead:
            for row_ts, laser, image in self.rows:
                if laser == protos.TOP and row_ts in self.wanted:
                    self.ahead[row_ts] = image[1]
                    if row_ts == ts:
                        break
        if ts not in self.ahead:
            raise DataError(f"frame {ts}: the TOP lidar has no row in the lidar_pose component", self.path)
        image = self.ahead.pop(ts)
        if image is None:
            raise DataError(f"frame {ts}: the TOP lidar's pixel pose is empty in the lidar_pose component", self.path)
        return image


def _check_in_lidar(seg: V2Segment, frames: np.ndarray, component: str, keys: dict) -> None:
    """Every frame ``keys`` has of ``component`` must be a frame of the lidar component."""
    extra = sorted(set(keys) - set(frames.tolist()))
    if extra:
        raise DataError(f"{component} component: {len(extra)} frame(s) (first: {extra[0]}) are not in the lidar "
                        "component: the components do not join", seg.file(component))


def _check_joins(seg: V2Segment, frames: np.ndarray, poses: dict, labels: dict | None) -> None:
    lost = [t for t in frames.tolist() if t not in poses]
    if lost:
        raise DataError(f"{len(lost)} frame(s) of the lidar component (first: {lost[0]}) are not in the vehicle_pose "
                        "component: the components do not join", seg.file(v2.VEHICLE_POSE))
    _check_in_lidar(seg, frames, v2.VEHICLE_POSE, poses)
    _check_in_lidar(seg, frames, v2.BOX, labels or {})


def iter_labels(seg: V2Segment) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """``(timestamp, labels)`` of every frame of a v2 segment, in timestamp order, frames without labels
    included (the arrays of :func:`conquer.wod.frame_labels`), without reading a range image. Raises
    DataError for boxes of frames the lidar component lacks, as :func:`iter_frames`."""
    frames = _frame_keys(seg)[0]
    labels = read_labels(seg)
    _check_in_lidar(seg, frames, v2.BOX, labels)
    for ts in frames.tolist():
        yield int(ts), labels.get(int(ts), empty_labels())


def iter_frames(seg: V2Segment, returns: Sequence[int] = (1, 2), with_labels: bool = True, stride: int = 1
                ) -> Iterator[tuple[int, FrameData]]:
    """``(frame index, FrameData)`` of every ``stride``-th frame of a v2 segment, in timestamp order.

    The points and labels are those :func:`conquer.wod.decode_frame` gives for the v1 Frame of
    the same data. Raises DataError (naming the file and the component) for a missing, damaged
    or foreign-schema component file, or components that do not join.
    """
    check_returns(returns)
    frames, rows_left = _frame_keys(seg)
    calibs, poses = read_calibrations(seg), read_vehicle_poses(seg)
    labels = read_labels(seg) if with_labels else None
    _check_joins(seg, frames, poses, labels)
    order = frames[::stride].tolist()
    wanted = set(order)
    left = dict(zip(frames.tolist(), rows_left.tolist()))
    pixel_poses = _PixelPoses(seg, wanted)
    pending: dict[int, dict[tuple[int, int], np.ndarray | None]] = {ts: {} for ts in order}
    nxt = 0
    for ts, laser, image in _rows(seg, v2.LIDAR, returns):
        if ts in wanted:
            pending[ts].update({(r, laser): image[r] for r in returns})
        left[ts] -= 1
        while nxt < len(order) and left[order[nxt]] == 0:
            done = order[nxt]
            frame_labels = labels.get(done, empty_labels()) if labels is not None else empty_labels()
            yield nxt * stride, _frame(seg, done, pending.pop(done), returns, calibs, poses[done], pixel_poses,
                                       frame_labels)
            nxt += 1


def _frame(seg: V2Segment, ts: int, images_of: dict[tuple[int, int], np.ndarray | None], returns: Sequence[int],
           calibs: dict[int, LaserCalibration], pose: np.ndarray, pixel_poses: _PixelPoses,
           labels: dict[str, np.ndarray]) -> FrameData:
    """One frame's points (by return, then laser name, as the v1 reader) and labels."""
    parts = []
    top_pose = None
    for ret in returns:
        for laser in sorted({name for r, name in images_of if r == ret}):
            image = images_of[(ret, laser)]
            if image is None:
                continue
            if laser not in calibs:
                raise DataError(f"frame {ts}: laser {laser} has no row in the lidar_calibration component: the "
                                "components do not join", seg.file(v2.CALIBRATION))
            if laser == protos.TOP and top_pose is None:
                top_pose = pixel_poses.get(ts)
            li = LaserImage(image, calibs[laser], ret, top_pose if laser == protos.TOP else None)
            try:
                li.check()
            except ValueError as exc:
                raise DataError(f"lidar component: frame {ts}, laser {laser}, return {ret}: {exc}",
                                seg.file(v2.LIDAR)) from None
            parts.append(li)
    points, nlz, lidar, ret_index = point_cloud(parts, pose)
    return FrameData(segment=seg.name, timestamp_micros=ts, pose=pose, points=points, nlz=nlz, lidar=lidar,
                     return_index=ret_index, labels=labels)
