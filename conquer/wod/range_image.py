"""Range images -> lidar points, the conversion both WOD readers (v1 Frames, v2 parquet) share.

It reproduces the official ``convert_range_image_to_point_cloud`` of ``frame_utils`` (v1)
and ``v2.perception.utils.lidar_utils`` (v2), conformance-tested against both: per row an
inclination (TOP: the calibration's non-uniform ``beam_inclinations``; side lidars: uniform
between min and max), per column the azimuth ``((W - j - 0.5) / W * 2 - 1) * pi -
atan2(E[1,0], E[0,0])``, the lidar extrinsic ``E``, and for TOP the per-pixel vehicle pose
that undoes the ego motion during the sweep. Computed in float64 (the official code runs in
float32, which at WOD's poses, ~5e4 m from the world origin, rounds TOP points by ~1e-2 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.wod.geometry import rotate_rpy

#: Points of one frame: x, y, z, intensity, elongation.
POINT_FEATURES = 5


@dataclass(frozen=True)
class LaserCalibration:
    """One lidar's calibration, as both WOD formats store it."""

    name: int  # LaserName code (TOP 1, FRONT 2, SIDE_LEFT 3, SIDE_RIGHT 4, REAR 5)
    extrinsic: np.ndarray  # [4, 4] float64, lidar -> vehicle
    beam_inclinations: np.ndarray | None  # [H] float64 ascending (TOP), None: uniform in [min, max]
    inclination_min: float
    inclination_max: float

    def row_inclinations(self, height: int) -> np.ndarray:
        """Per-row inclination [H] (row 0 = highest beam), as the official code computes it."""
        if self.beam_inclinations is not None and len(self.beam_inclinations):
            incl = np.asarray(self.beam_inclinations, dtype=np.float64)
            if incl.shape[0] != height:
                raise ValueError(f"{incl.shape[0]} beam inclinations for a range image of {height} rows")
        else:
            lo, hi = self.inclination_min, self.inclination_max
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


@dataclass
class LaserPoints:
    """The points of one range image (one lidar, one return)."""

    points: np.ndarray  # [N, 5] float32 x, y, z, intensity, elongation (vehicle frame)
    nlz: np.ndarray  # [N] bool
    lidar: int
    return_index: int


def laser_points(image: np.ndarray, calib: LaserCalibration, ret: int, pixel_pose: np.ndarray | None,
                 frame_pose: np.ndarray) -> LaserPoints:
    """One range image [H, W, >=4] (range, intensity, elongation, NLZ) -> its points.

    ``pixel_pose`` [H, W, 6] is given for TOP (the pose of return 1 serves both returns, as
    in the official code). Raises ValueError for an image of the wrong shape.
    """
    if image.ndim != 3 or image.shape[2] < 4:
        raise ValueError(f"range image shape {image.shape}")
    if pixel_pose is not None and pixel_pose.shape[:2] != image.shape[:2]:
        raise ValueError(f"pixel pose shape {pixel_pose.shape} for a range image of shape {image.shape}")
    incl = calib.row_inclinations(image.shape[0])
    xyz, flat = range_image_to_points(image[..., 0], calib.extrinsic, incl, pixel_pose, frame_pose)
    feats = image.reshape(-1, image.shape[2])[flat]
    return LaserPoints(np.concatenate([xyz.astype(np.float32), feats[:, 1:3]], axis=1), feats[:, 3] > 0,
                       calib.name, ret)


def concatenate(parts: list[LaserPoints]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(points [N, 5] float32, nlz [N] bool, lidar [N] uint8, return index [N] uint8) of the parts, in order."""
    if not parts:
        return (np.zeros((0, POINT_FEATURES), np.float32), np.zeros(0, bool), np.zeros(0, np.uint8),
                np.zeros(0, np.uint8))
    return (np.concatenate([p.points for p in parts]), np.concatenate([p.nlz for p in parts]),
            np.concatenate([np.full(len(p.points), p.lidar, np.uint8) for p in parts]),
            np.concatenate([np.full(len(p.points), p.return_index, np.uint8) for p in parts]))


def check_returns(returns) -> None:
    """Raise ValueError unless every return is 1 or 2."""
    for ret in returns:
        if ret not in (1, 2):
            raise ValueError(f"returns must be 1 and/or 2, got {ret}")
