"""Frame proto -> lidar points (from range images) and laser labels, without TensorFlow.

The range image conversion is :mod:`conquer.wod.range_image`'s (conformance-tested against the
official ``frame_utils``). Points are in the vehicle frame of the frame's ``pose``, ordered by
return, then lidar name (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR), then range-image row-major
order (as OpenPCDet concatenates them).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from conquer.classes import KEPT_TYPES
from conquer.errors import DataError
from conquer.frame_id import make_frame_id
from conquer.wod import protos
from conquer.wod.range_image import (
    LaserCalibration,
    LaserImage,
    check_returns,
    column_azimuths,
    point_cloud,
    range_image_to_points,
)

__all__ = ["FrameData", "calibration", "column_azimuths", "decode_frame", "decode_matrix_float", "frame_labels",
           "frame_points", "inclinations", "inflate", "range_image_to_points"]

try:  # ISA-L's inflate is ~2x faster than zlib's on range images, with the same output.
    from isal.isal_zlib import decompress as _inflate
    from isal.isal_zlib import error as _InflateError
except ImportError:  # pragma: no cover - isal is a dependency; plain zlib still works
    _inflate, _InflateError = zlib.decompress, zlib.error


@dataclass
class FrameData:
    """One decoded frame: points with per-point attributes, and labels."""

    segment: str
    timestamp_micros: int
    pose: np.ndarray  # [4, 4] float64, vehicle -> world
    points: np.ndarray  # [N, 5] float32 x, y, z, intensity, elongation (vehicle frame)
    nlz: np.ndarray  # [N] bool, point lies in a no-label zone
    lidar: np.ndarray  # [N] uint8, LaserName of the point's lidar
    return_index: np.ndarray  # [N] uint8, 1 or 2
    labels: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def frame_id(self) -> str:
        return make_frame_id(self.segment, self.timestamp_micros)


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


_INFLATED: dict[object, int] = {}  # a field's last inflated size: a segment's frames repeat them


def inflate(compressed: bytes, field: object = None) -> bytes:
    """zlib ``compressed`` inflated (with isal), sized by the last inflated size of ``field`` (e.g. a
    lidar and return): an output buffer of the right size spares the block joining copy, ~10 % of
    the inflate time of a range image."""
    hint = _INFLATED.get(field) if field is not None else None
    buf = _inflate(compressed, bufsize=hint + 64) if hint else _inflate(compressed)
    if field is not None:
        _INFLATED[field] = len(buf)
    return buf


def decode_matrix_float(compressed: bytes, field: object = None) -> np.ndarray:
    """zlib-compressed serialized ``MatrixFloat`` -> float32 array of its ``shape.dims``
    (``field``: see :func:`inflate`).

    The packed ``data`` field is read straight from the wire with ``np.frombuffer``:
    going through the protobuf repeated-field container costs ~10x more for a
    range image of a few hundred thousand floats, and this is prepare's hot path.
    """
    buf = inflate(compressed, field)
    data: np.ndarray | None = None
    dims: list[int] = []
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire != 2:  # non-packed data or unexpected fields: let protobuf handle it
            return _decode_matrix_slow(buf)
        size, pos = _varint(buf, pos)
        if number == 1:
            data = np.frombuffer(buf, dtype="<f4", count=size // 4, offset=pos)
        elif number == 2:
            dims = _shape_dims(buf, pos, pos + size)
        pos += size
    if data is None:
        data = np.zeros(0, dtype=np.float32)
    return data.reshape(dims).astype(np.float32, copy=False)


def _shape_dims(buf: bytes, start: int, end: int) -> list[int]:
    """``MatrixShape.dims`` of the message in ``buf[start:end]``: a few varints, read here (a protobuf
    parse per image costs more than the rest of its header); packed dims or other fields go to protobuf."""
    dims: list[int] = []
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos)
        if key != 8:  # field 1 (dims), varint
            return list(protos.MatrixShape.FromString(buf[start:end]).dims)
        dim, pos = _varint(buf, pos)
        dims.append(dim)
    return dims


def _decode_matrix_slow(buf: bytes) -> np.ndarray:
    m = protos.MatrixFloat.FromString(buf)
    return np.asarray(m.data, dtype=np.float32).reshape(list(m.shape.dims))


_CALIBRATIONS: dict[bytes, LaserCalibration] = {}  # by proto bytes: a segment's frames repeat them


def calibration(calib, need_extrinsic: bool = True) -> LaserCalibration:
    """A ``LaserCalibration`` proto as the readers' :class:`LaserCalibration`; ValueError
    for an extrinsic that is not 16 values (unless ``need_extrinsic`` is False). The same object
    for the same proto, so what the conversion derives from it is computed once per segment."""
    key = calib.SerializeToString() + (b"" if need_extrinsic else b"-")
    known = _CALIBRATIONS.get(key)
    if known is None:
        if len(_CALIBRATIONS) >= 64:  # a few segments' lidars
            _CALIBRATIONS.clear()
        known = _CALIBRATIONS[key] = _calibration(calib, need_extrinsic)
        for array in (known.extrinsic, known.beam_inclinations):  # shared by every frame: not to be changed
            if array is not None:
                array.flags.writeable = False
    return known


def _calibration(calib, need_extrinsic: bool) -> LaserCalibration:
    transform = calib.extrinsic.transform
    if len(transform) != 16 and need_extrinsic:
        raise ValueError(f"extrinsic of {len(transform)} values, not 16")
    return LaserCalibration(
        name=int(calib.name),
        extrinsic=np.asarray(transform, dtype=np.float64).reshape(4, 4) if len(transform) == 16 else np.eye(4),
        beam_inclinations=np.asarray(calib.beam_inclinations, dtype=np.float64) if calib.beam_inclinations else None,
        inclination_min=float(calib.beam_inclination_min),
        inclination_max=float(calib.beam_inclination_max),
    )


def inclinations(calib, height: int) -> np.ndarray:
    """Per-row inclination [H] (row 0 = highest beam) of a ``LaserCalibration`` proto."""
    return calibration(calib, need_extrinsic=False).row_inclinations(height)


def _parse_frame(record: bytes):
    try:
        return protos.Frame.FromString(record)
    except Exception as exc:  # protobuf raises DecodeError, or others on garbage
        raise DataError(f"record is not a WOD Frame proto ({type(exc).__name__})") from None


def _points_from_frame(frame, returns: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if not frame.lasers or not frame.context.laser_calibrations:
        raise DataError("frame has no lidar data (no lasers or no laser calibrations)")
    check_returns(returns)
    frame_pose = np.asarray(frame.pose.transform, dtype=np.float64).reshape(4, 4)
    # A generator: each image is converted as soon as it is inflated, while it is in the CPU's cache.
    return point_cloud(_laser_images(frame, returns), frame_pose)


def _laser_images(frame, returns: Sequence[int]) -> Iterator[LaserImage]:
    """The frame's range images of ``returns`` (by return, then lidar name), decoded one at a time."""
    lasers = {laser.name: laser for laser in frame.lasers}
    calibs = sorted(frame.context.laser_calibrations, key=lambda c: c.name)
    top_pose = None
    for ret in returns:
        for calib in calibs:
            laser = lasers.get(calib.name)
            if laser is None:
                continue
            # Read once: each read of a bytes field copies it.
            compressed = (laser.ri_return1 if ret == 1 else laser.ri_return2).range_image_compressed
            if not compressed:
                continue
            try:
                image = decode_matrix_float(compressed, (calib.name, ret))  # [H, W, 4]
                pixel_pose = None
                if calib.name == protos.TOP:
                    if top_pose is None:
                        # The official code reads the pose of return 1 and uses it for both.
                        top_pose = decode_matrix_float(laser.ri_return1.range_image_pose_compressed, (calib.name, 0))
                    pixel_pose = top_pose
                li = LaserImage(image, calibration(calib), ret, pixel_pose)  # memoised: one object per segment
                li.check()
            except (zlib.error, _InflateError, ValueError) as exc:
                name = protos.LASER_NAMES.get(calib.name, str(calib.name))
                raise DataError(f"bad range image of lidar {name}, return {ret}: {exc}") from None
            yield li


def _labels_from_frame(frame) -> dict[str, np.ndarray]:
    kept = [lab for lab in frame.laser_labels if lab.type in KEPT_TYPES]
    boxes = np.array(
        [
            (b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading)
            for b in (lab.box for lab in kept)
        ],
        dtype=np.float64,
    ).reshape(-1, 7)
    return {
        "boxes": boxes,
        "label": np.array([lab.type for lab in kept], dtype=np.int64),
        "num_points": np.array([lab.num_lidar_points_in_box for lab in kept], dtype=np.int64),
        "difficulty": np.array([lab.detection_difficulty_level for lab in kept], dtype=np.int64),
        "id": np.array([lab.id for lab in kept], dtype=object),
        "speed": np.array([(lab.metadata.speed_x, lab.metadata.speed_y) for lab in kept], dtype=np.float64).reshape(
            -1, 2
        ),
    }


def decode_frame(record: bytes, returns: Sequence[int] = (1, 2)) -> FrameData:
    """Decode a serialized Frame into points (all lidars, the given returns) and labels."""
    frame = _parse_frame(record)
    points, nlz, lidar, ret = _points_from_frame(frame, returns)
    return FrameData(
        segment=frame.context.name,
        timestamp_micros=int(frame.timestamp_micros),
        pose=np.asarray(frame.pose.transform, dtype=np.float64).reshape(4, 4)
        if len(frame.pose.transform) == 16
        else np.eye(4),
        points=points,
        nlz=nlz,
        lidar=lidar,
        return_index=ret,
        labels=_labels_from_frame(frame),
    )


def frame_points(record: bytes, returns: Sequence[int] = (1, 2)) -> np.ndarray:
    """Points of a serialized Frame: float32 ``(N, 5)`` x, y, z, intensity, elongation.

    Vehicle frame, all five lidars; ``returns`` picks first (1) and/or second (2)
    returns (default both, as the released ConQueR code and OpenPCDet use). Points in
    no-label zones are kept; :func:`decode_frame` also gives their flag.
    """
    return _points_from_frame(_parse_frame(record), returns)[0]


def frame_key_labels(record: bytes) -> tuple[str, int, dict[str, np.ndarray]]:
    """(segment, timestamp_micros, :func:`frame_labels`) of a serialized Frame, its points left undecoded."""
    frame = _parse_frame(record)
    return frame.context.name, int(frame.timestamp_micros), _labels_from_frame(frame)


def frame_labels(record: bytes) -> dict[str, np.ndarray]:
    """Laser labels of a serialized Frame (Vehicle, Pedestrian, Cyclist; signs dropped).

    Returns a dict of arrays over the M kept labels: ``boxes`` (M, 7: x, y, z, length,
    width, height, heading, vehicle frame), ``label`` (WOD type codes 1/2/4),
    ``num_points`` (``num_lidar_points_in_box``), ``difficulty`` (the raw
    ``detection_difficulty_level``: 0 unknown, 1, 2), ``id`` (object ids), ``speed``
    (M, 2: speed_x, speed_y).
    """
    return _labels_from_frame(_parse_frame(record))
