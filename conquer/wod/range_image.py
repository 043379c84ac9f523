"""Range images -> lidar points, the conversion both WOD readers (v1 Frames, v2 parquet) share.

It reproduces the official ``convert_range_image_to_point_cloud`` of ``frame_utils`` (v1)
and ``v2.perception.utils.lidar_utils`` (v2), conformance-tested against both: per row an
inclination (TOP: the calibration's non-uniform ``beam_inclinations``; side lidars: uniform
between min and max), per column the azimuth ``((W - j - 0.5) / W * 2 - 1) * pi -
atan2(E[1,0], E[0,0])``, the lidar extrinsic ``E``, and for TOP the per-pixel vehicle pose
that undoes the ego motion during the sweep.

:func:`point_cloud` is the fast path both readers use: cached per-pixel rays and, for TOP, the
sweep's motion relative to the frame pose, in float32 (:mod:`conquer.wod.rays` says why that
is exact enough: ~1e-5 m). :func:`range_image_to_points` is the same conversion in float64 per
pixel, for pixel poses that vary down a column. The official code runs in float32 on world
coordinates, which at WOD's poses (~5e4 m from the world origin) rounds TOP points by ~1e-2 m;
the conformance tests hold ours to 1e-4 m against the official functions run in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.wod.geometry import rotate_rpy
from conquer.wod.rays import column_azimuths, column_poses, pixel_rays, sweep_transforms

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
class LaserImage:
    """One range image to convert: one lidar, one return."""

    image: np.ndarray  # [H, W, >=4] range, intensity, elongation, NLZ
    calib: LaserCalibration
    return_index: int
    pixel_pose: np.ndarray | None = None  # [H, W, 6] for TOP (return 1's pose serves both returns)

    def check(self) -> None:
        """ValueError for an image of the wrong shape, or inclinations / pixel pose that do not fit it."""
        if self.image.ndim != 3 or self.image.shape[2] < 4:
            raise ValueError(f"range image shape {self.image.shape}")
        if self.pixel_pose is not None and (self.pixel_pose.ndim != 3 or self.pixel_pose.shape[2] != 6
                                            or self.pixel_pose.shape[:2] != self.image.shape[:2]):
            raise ValueError(f"pixel pose shape {self.pixel_pose.shape} for a range image of shape {self.image.shape}")
        self.calib.row_inclinations(self.image.shape[0])


def point_cloud(images: list[LaserImage], frame_pose: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points of a frame's range images, in the order given: ``(points [N, 5] float32 x, y, z,
    intensity, elongation; nlz [N] bool; lidar [N] uint8; return index [N] uint8)``.

    Points of the valid (range > 0) pixels, each ``origin + range * ray`` with the lidar's cached
    rays (:mod:`conquer.wod.rays`) in float32, the TOP sweep's motion applied per column; written
    straight into the output arrays (no per-lidar arrays to concatenate). Call
    :meth:`LaserImage.check` on each first.
    """
    flats = [np.flatnonzero(li.image.reshape(-1, li.image.shape[2])[:, 0] > 0) for li in images]
    total = sum(len(f) for f in flats)
    points = np.empty((total, POINT_FEATURES), np.float32)
    nlz = np.empty(total, bool)
    lidar = np.empty(total, np.uint8)
    ret = np.empty(total, np.uint8)
    sweeps: dict[int, tuple] = {}  # one TOP pixel pose serves both returns: its transforms once
    start = 0
    for li, flat in zip(images, flats):
        end = start + len(flat)
        feats = np.take(li.image.reshape(-1, li.image.shape[2]), flat, axis=0)  # take: 3x faster than [flat]
        _xyz(li, flat, feats[:, 0], frame_pose, sweeps, points[start:end, :3])
        points[start:end, 3:5] = feats[:, 1:3]
        np.greater(feats[:, 3], 0, out=nlz[start:end])
        lidar[start:end] = li.calib.name
        ret[start:end] = li.return_index
        start = end
    return points, nlz, lidar, ret


def _xyz(li: LaserImage, flat: np.ndarray, rng: np.ndarray, frame_pose: np.ndarray, sweeps: dict,
         out: np.ndarray) -> None:
    """Vehicle-frame xyz of the pixels ``flat`` with ranges ``rng`` [N], written into ``out`` [N, 3]."""
    h, w = li.image.shape[:2]
    incl = li.calib.row_inclinations(h)
    rays = pixel_rays(li.calib.extrinsic, incl, w)
    # Per coordinate on 1-D arrays: numpy's row-wise [N, 3] loops cost ~3x more.
    if li.pixel_pose is None:
        for k in range(3):
            np.multiply(np.take(rays.directions[k], flat), rng, out=out[:, k])
            out[:, k] += np.float32(rays.origin[k])
        return
    key = id(li.pixel_pose)
    if key not in sweeps:
        col_pose = column_poses(li.pixel_pose)
        if col_pose is None:
            sweeps[key] = None
        else:
            m, o = sweep_transforms(col_pose, frame_pose, rays.origin)
            # Each column's rays turned by its transform, column-major [W * H, 3] (no transposed copy).
            sweeps[key] = (np.matmul(rays.by_column, m.transpose(0, 2, 1)).reshape(-1, 3), o)
    if sweeps[key] is None:  # a pose that varies down a column: the exact per-pixel path
        out[:] = range_image_to_points(li.image[..., 0], li.calib.extrinsic, incl, li.pixel_pose, frame_pose)[0]
        return
    directions, offsets = sweeps[key]
    row, col = np.divmod(flat, w)
    index = col * h + row
    for k in range(3):
        np.multiply(np.take(directions[:, k], index), rng, out=out[:, k])
        out[:, k] += np.take(offsets[:, k], col)


def check_returns(returns) -> None:
    """Raise ValueError unless every return is 1 or 2."""
    for ret in returns:
        if ret not in (1, 2):
            raise ValueError(f"returns must be 1 and/or 2, got {ret}")
