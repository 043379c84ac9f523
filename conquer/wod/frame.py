"""Frame proto -> lidar points (from range images) and laser labels, without TensorFlow.

The conversion reproduces the official ``frame_utils.convert_range_image_to_point_cloud``
(conformance-tested against it): per row an inclination (TOP: the calibration's
non-uniform ``beam_inclinations``; side lidars: uniform between min and max), per column
the azimuth ``((W - j - 0.5) / W * 2 - 1) * pi - atan2(E[1,0], E[0,0])``, the lidar
extrinsic ``E``, and for TOP the per-pixel vehicle pose (``range_image_pose``) that
undoes the ego motion during the sweep. Points are in the vehicle frame of the frame's
``pose``, ordered by return, then lidar name (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR),
then range-image row-major order (as OpenPCDet concatenates them).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from conquer.classes import KEPT_TYPES
from conquer.errors import DataError
from conquer.frame_id import make_frame_id
from conquer.wod import protos
from conquer.wod.geometry import rotate_rpy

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


def decode_matrix_float(compressed: bytes) -> np.ndarray:
    """zlib-compressed serialized ``MatrixFloat`` -> float32 array of its ``shape.dims``.

    The packed ``data`` field is read straight from the wire with ``np.frombuffer``:
    going through the protobuf repeated-field container costs ~10x more for a
    range image of a few hundred thousand floats, and this is prepare's hot path.
    """
    buf = _inflate(compressed)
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
            dims = list(protos.MatrixShape.FromString(buf[pos : pos + size]).dims)
        pos += size
    if data is None:
        data = np.zeros(0, dtype=np.float32)
    return data.reshape(dims).astype(np.float32, copy=False)


def _decode_matrix_slow(buf: bytes) -> np.ndarray:
    m = protos.MatrixFloat.FromString(buf)
    return np.asarray(m.data, dtype=np.float32).reshape(list(m.shape.dims))


def inclinations(calib, height: int) -> np.ndarray:
    """Per-row inclination [H] (row 0 = highest beam), as the official code computes it."""
    if len(calib.beam_inclinations) > 0:
        incl = np.asarray(calib.beam_inclinations, dtype=np.float64)
        if incl.shape[0] != height:
            raise ValueError(f"{incl.shape[0]} beam inclinations for a range image of {height} rows")
    else:
        lo, hi = calib.beam_inclination_min, calib.beam_inclination_max
        incl = lo + (0.5 + np.arange(height, dtype=np.float64)) / height * (hi - lo)
    return incl[::-1]


def column_azimuths(extrinsic: np.ndarray, width: int) -> np.ndarray:
    """Per-column azimuth [W] in the lidar frame, the official convention."""
    az_correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    ratios = (np.arange(width, 0, -1, dtype=np.float64) - 0.5) / width
    return (ratios * 2.0 - 1.0) * np.pi - az_correction


def range_image_to_points(
    rng: np.ndarray,
    extrinsic: np.ndarray,
    inclination: np.ndarray,
    pixel_pose: np.ndarray | None = None,
    frame_pose: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points of the valid (range > 0) pixels of one range image.

    Args:
        rng: [H, W] ranges in metres.
        extrinsic: [4, 4] lidar -> vehicle.
        inclination: [H] per-row inclination (row 0 first).
        pixel_pose: optional [H, W, 6] roll, pitch, yaw, x, y, z of the vehicle in the
            world at each pixel's capture time (TOP lidar only).
        frame_pose: [4, 4] vehicle -> world at the frame timestamp; needed with pixel_pose.

    Returns:
        ``(xyz [N, 3] float64 in the vehicle frame, flat pixel indices [N])``.
    """
    height, width = rng.shape
    flat = np.flatnonzero(rng.reshape(-1) > 0)
    rows, cols = np.divmod(flat, width)
    r = rng.reshape(-1)[flat].astype(np.float64)
    # Trig once per column / row, then gather: 3 gathers instead of 4 trig calls per point.
    az = column_azimuths(extrinsic, width)
    cos_az, sin_az = np.cos(az)[cols], np.sin(az)[cols]
    r_cos_inc = r * np.cos(inclination)[rows]
    local = np.stack([cos_az * r_cos_inc, sin_az * r_cos_inc, np.sin(inclination)[rows] * r], axis=1)
    xyz = local @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    if pixel_pose is not None:
        if frame_pose is None:
            raise ValueError("frame_pose must be given with pixel_pose")
        pp = pixel_pose.reshape(-1, 6)[flat].astype(np.float64)
        world = rotate_rpy(xyz, pp[:, 0], pp[:, 1], pp[:, 2]) + pp[:, 3:6]
        xyz = (world - frame_pose[:3, 3]) @ frame_pose[:3, :3]  # inverse of a rigid transform
    return xyz, flat


def _parse_frame(record: bytes):
    try:
        return protos.Frame.FromString(record)
    except Exception as exc:  # protobuf raises DecodeError, or others on garbage
        raise DataError(f"record is not a WOD Frame proto ({type(exc).__name__})") from None


def _points_from_frame(frame, returns: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if not frame.lasers or not frame.context.laser_calibrations:
        raise DataError("frame has no lidar data (no lasers or no laser calibrations)")
    for ret in returns:
        if ret not in (1, 2):
            raise ValueError(f"returns must be 1 and/or 2, got {ret}")
    lasers = {laser.name: laser for laser in frame.lasers}
    calibs = sorted(frame.context.laser_calibrations, key=lambda c: c.name)
    frame_pose = np.asarray(frame.pose.transform, dtype=np.float64).reshape(4, 4)
    top_pose = None
    pts, nlz, lidar_ids, ret_ids = [], [], [], []
    for ret in returns:
        for calib in calibs:
            laser = lasers.get(calib.name)
            if laser is None:
                continue
            ri = laser.ri_return1 if ret == 1 else laser.ri_return2
            if not ri.range_image_compressed:
                continue
            try:
                image = decode_matrix_float(ri.range_image_compressed)  # [H, W, 4]
                if image.ndim != 3 or image.shape[2] < 4:
                    raise ValueError(f"range image shape {image.shape}")
                pixel_pose = None
                if calib.name == protos.TOP:
                    if top_pose is None:
                        # The official code reads the pose of return 1 and uses it for both.
                        top_pose = decode_matrix_float(laser.ri_return1.range_image_pose_compressed)
                    pixel_pose = top_pose
                extrinsic = np.asarray(calib.extrinsic.transform, dtype=np.float64).reshape(4, 4)
                incl = inclinations(calib, image.shape[0])
                xyz, flat = range_image_to_points(image[..., 0], extrinsic, incl, pixel_pose, frame_pose)
            except (zlib.error, _InflateError, ValueError) as exc:
                name = protos.LASER_NAMES.get(calib.name, str(calib.name))
                raise DataError(f"bad range image of lidar {name}, return {ret}: {exc}") from None
            feats = image.reshape(-1, image.shape[2])[flat]
            pts.append(np.concatenate([xyz.astype(np.float32), feats[:, 1:3]], axis=1))
            nlz.append(feats[:, 3] > 0)
            lidar_ids.append(np.full(len(flat), calib.name, dtype=np.uint8))
            ret_ids.append(np.full(len(flat), ret, dtype=np.uint8))
    if not pts:
        return (
            np.zeros((0, 5), np.float32),
            np.zeros(0, bool),
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint8),
        )
    return np.concatenate(pts), np.concatenate(nlz), np.concatenate(lidar_ids), np.concatenate(ret_ids)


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


def frame_labels(record: bytes) -> dict[str, np.ndarray]:
    """Laser labels of a serialized Frame (Vehicle, Pedestrian, Cyclist; signs dropped).

    Returns a dict of arrays over the M kept labels: ``boxes`` (M, 7: x, y, z, length,
    width, height, heading, vehicle frame), ``label`` (WOD type codes 1/2/4),
    ``num_points`` (``num_lidar_points_in_box``), ``difficulty`` (the raw
    ``detection_difficulty_level``: 0 unknown, 1, 2), ``id`` (object ids), ``speed``
    (M, 2: speed_x, speed_y).
    """
    return _labels_from_frame(_parse_frame(record))
