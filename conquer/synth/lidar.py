"""The five lidars of a synthetic vehicle: calibrations and the ray of each pixel.

TOP has 64-style non-uniform beam inclinations; the four side lidars have uniform ones.
Pixels map to rays exactly as the official range image conversion maps them, so reading
a segment back gives the ray-cast hit points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.synth.presets import SynthPreset
from conquer.wod import protos
from conquer.wod.frame import column_azimuths
from conquer.wod.geometry import rotation_rpy, transform_matrix

#: The side lidars: name, mounting position (vehicle frame, m) and yaw.
_SIDE_MOUNTS = (
    (protos.FRONT, (4.07, 0.0, 0.69), 0.0),
    (protos.SIDE_LEFT, (3.24, 1.03, 0.98), np.pi / 2),
    (protos.SIDE_RIGHT, (3.24, -1.03, 0.98), -np.pi / 2),
    (protos.REAR, (-1.15, 0.0, 0.46), np.pi),
)


@dataclass
class LidarSpec:
    """Calibration and sensor model of one lidar."""

    name: int
    extrinsic: np.ndarray  # [4, 4] lidar -> vehicle
    rows: int
    cols: int
    beam_inclinations: np.ndarray | None  # ascending [rows], or None for uniform
    inclination_min: float
    inclination_max: float
    max_range: float
    half_fov: float  # horizontal half field of view (rad), pi for 360 degrees

    def row_inclinations(self) -> np.ndarray:
        """Per-row inclination, row 0 the highest beam (the official order)."""
        if self.beam_inclinations is not None:
            return self.beam_inclinations[::-1]
        lo, hi = self.inclination_min, self.inclination_max
        return (lo + (0.5 + np.arange(self.rows)) / self.rows * (hi - lo))[::-1]


def make_lidars(preset: SynthPreset) -> list[LidarSpec]:
    """The five lidars with WOD-like mounting positions and fields of view."""
    # TOP: beams bunch up near the horizon as on the real sensor (-17.6 .. +2.4 deg).
    u = np.linspace(0.0, 1.0, preset.top_rows)
    top_incl = np.sort(np.deg2rad(2.4) - np.deg2rad(20.0) * u**1.6)
    top = LidarSpec(
        name=protos.TOP,
        extrinsic=transform_matrix(rotation_rpy(0.002, -0.004, 0.0265), np.array([1.43, 0.0, 2.184])),
        rows=preset.top_rows,
        cols=preset.top_cols,
        beam_inclinations=top_incl,
        inclination_min=float(top_incl[0]),
        inclination_max=float(top_incl[-1]),
        max_range=75.0,
        half_fov=np.pi,
    )
    sides = [
        LidarSpec(
            name=name,
            extrinsic=transform_matrix(rotation_rpy(0.0, 0.0, yaw), np.array(xyz)),
            rows=preset.side_rows,
            cols=preset.side_cols,
            beam_inclinations=None,
            inclination_min=float(np.deg2rad(-89.0)),
            inclination_max=float(np.deg2rad(30.0)),
            max_range=20.0,
            half_fov=np.deg2rad(100.0),
        )
        for name, xyz, yaw in _SIDE_MOUNTS
    ]
    return [top, *sides]


def pixel_directions(lidar: LidarSpec) -> np.ndarray:
    """Unit ray direction of every pixel in the lidar frame, [H, W, 3], as the official
    conversion maps pixels (row inclinations, column azimuths)."""
    h, w = lidar.rows, lidar.cols
    incl = lidar.row_inclinations()
    az = column_azimuths(lidar.extrinsic, w)
    return np.stack(
        [
            np.cos(az)[None, :] * np.cos(incl)[:, None],
            np.sin(az)[None, :] * np.cos(incl)[:, None],
            np.broadcast_to(np.sin(incl)[:, None], (h, w)),
        ],
        axis=-1,
    )


def in_field_of_view(lidar: LidarSpec, d_local: np.ndarray) -> np.ndarray:
    """Whether each pixel direction ``d_local`` [H, W, 3] is inside the horizontal field of
    view -> [H * W] bool."""
    rel_az = np.angle(np.exp(1j * (np.arctan2(d_local[..., 1], d_local[..., 0])))).reshape(-1)
    return np.abs(rel_az) <= lidar.half_fov
