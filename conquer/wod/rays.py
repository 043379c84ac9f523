"""What the fast range image conversion precomputes: each lidar's per-pixel rays, and the TOP
sweep's motion per column relative to the frame pose.

A lidar's calibration is fixed for a segment, so the unit ray of every pixel (row
inclination, column azimuth, extrinsic rotation) is computed once, in float64, and kept as
float32: a point is then ``origin + range * ray``, with no trigonometry per point. (Forming each
ray from per-row and per-column terms instead, to read less memory, was measured: no faster, and
twice the rounding, ~1e-5 m at 75 m.)

The TOP pixel pose (the vehicle pose at each pixel's capture time) holds world coordinates,
~5e4 m from the origin at WOD's poses, which float32 cannot carry to a millimetre. Its
transform *relative to the frame pose* is small (the ego moves metres during a sweep), so it
is formed in float64 per column and applied in float32 (~1e-5 m at 75 m range). WOD's TOP
fires all beams of a column at once, so a column shares one pose (row 0's is used); a pixel pose
whose rows are not all equal (checked over every pixel, valid or not) sends its images through the
exact per-pixel float64 path instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.wod.geometry import rotation_rpy


@dataclass(frozen=True)
class Rays:
    """The rays of one lidar's pixels in the vehicle frame."""

    directions: np.ndarray  # [3, H * W] float32 unit rays (x, y, z rows: 1-D gathers are ~3x faster), row-major
    origin: np.ndarray  # [3] float64, the lidar's position (extrinsic translation)


_CACHE: dict[tuple, Rays] = {}
_CACHE_SIZE = 32  # a few segments' five lidars; a worker reads one segment at a time


def column_azimuths(extrinsic: np.ndarray, width: int) -> np.ndarray:
    """Per-column azimuth [W] in the lidar frame, the official convention:
    ``((W - j - 0.5) / W * 2 - 1) * pi - atan2(E[1,0], E[0,0])``."""
    az_correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    ratios = (np.arange(width, 0, -1, dtype=np.float64) - 0.5) / width
    return (ratios * 2.0 - 1.0) * np.pi - az_correction


def pixel_rays(extrinsic: np.ndarray, inclination: np.ndarray, width: int) -> Rays:
    """The rays of a lidar with ``extrinsic`` [4, 4] and per-row ``inclination`` [H] (row 0 first),
    ``width`` columns; cached by these values."""
    key = (extrinsic.tobytes(), inclination.tobytes(), width)
    rays = _CACHE.get(key)
    if rays is None:
        az = column_azimuths(extrinsic, width)
        cos_inc = np.cos(inclination)[:, None]
        local = np.stack([np.cos(az)[None, :] * cos_inc, np.sin(az)[None, :] * cos_inc,
                          np.broadcast_to(np.sin(inclination)[:, None], (len(inclination), width))], axis=-1)
        grid = local @ extrinsic[:3, :3].T  # [H, W, 3] float64
        rays = Rays(np.ascontiguousarray(grid.reshape(-1, 3).T, dtype=np.float32), extrinsic[:3, 3].copy())
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.clear()
        _CACHE[key] = rays
    return rays


def sweep_transforms(col_pose: np.ndarray, frame_pose: np.ndarray, origin: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the vehicle-at-capture-time -> vehicle-at-frame-time transform applied to a ray
    from ``origin``: ``(M [W, 3, 3], O [W, 3])`` float32 with ``point = M @ (range * ray) + O``.

    ``M = Rf^T R_c`` and ``O = M @ origin + Rf^T (t_c - t_f)``, formed in float64 so that the
    world coordinates (t_c, t_f ~5e4 m) cancel before anything is rounded to float32.
    """
    rot = rotation_rpy(col_pose[:, 0], col_pose[:, 1], col_pose[:, 2])  # [W, 3, 3]
    rf, tf = frame_pose[:3, :3], frame_pose[:3, 3]
    m = np.matmul(rf.T, rot)  # not einsum: ~3x slower here
    o = m @ origin + (col_pose[:, 3:6] - tf) @ rf
    return m.astype(np.float32), o.astype(np.float32)
