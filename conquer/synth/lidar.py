"""The five lidars of a synthetic vehicle: calibrations and the ray of each pixel.

TOP has 64-style non-uniform beam inclinations; the four side lidars have uniform ones.
With ``calibrations = "real"`` the TOP inclinations are irregular beam by beam and every
extrinsic is slightly tilted, as measured calibrations are.
Pixels map to rays exactly as the official range image conversion maps them, so reading
a segment back gives the ray-cast hit points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.synth.presets import SynthPreset
from conquer.wod import protos
from conquer.wod.geometry import rotation_rpy, transform_matrix
from conquer.wod.range_image import column_azimuths

#: The side lidars: name, mounting position (vehicle frame, m) and yaw.
_SIDE_MOUNTS = (
    (protos.FRONT, (4.07, 0.0, 0.69), 0.0),
    (protos.SIDE_LEFT, (3.24, 1.03, 0.98), np.pi / 2),
    (protos.SIDE_RIGHT, (3.24, -1.03, 0.98), -np.pi / 2),
    (protos.REAR, (-1.15, 0.0, 0.46), np.pi),
)
#: ``calibrations = "simple"``: the TOP's (roll, pitch, yaw offset), rad; the side lidars are level.
_SIMPLE_TOP_TILT = (0.002, -0.004, 0.0265)
#: ``calibrations = "real"``: each lidar's fixed mounting error (roll, pitch, yaw offset), degrees.
#: Illustrative numbers of the size real WOD calibrations show (tenths of a degree to ~2 degrees,
#: the TOP yawed by ~ -1.5 degrees), not any real vehicle's values.
_REAL_TILT_DEG = {
    protos.TOP: (0.17, -0.41, -1.47),
    protos.FRONT: (0.43, -1.86, 0.0),
    protos.SIDE_LEFT: (-1.21, 0.62, 0.0),
    protos.SIDE_RIGHT: (0.88, -0.73, 0.0),
    protos.REAR: (-0.52, 1.49, 0.0),
}
#: Seed of the "real" TOP inclinations' per-beam offsets (fixed: the calibration is the vehicle's, not the segment's).
_REAL_BEAM_SEED = 20190611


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


def _top_inclinations(rows: int, calibrations: str) -> np.ndarray:
    """TOP beam inclinations [rows] ascending (rad), spanning -17.6 .. +2.4 deg as WOD's TOP."""
    # Beams bunch up near the horizon as on the real sensor.
    u = np.linspace(0.0, 1.0, rows)
    incl = np.sort(np.deg2rad(2.4) - np.deg2rad(20.0) * u**1.6)
    if calibrations == "simple":
        return incl
    # A measured calibration is irregular beam by beam: move each inner beam by up to 30% of
    # its smaller neighbouring gap, so two neighbours close in by < 60% of their gap (still
    # strictly increasing) and the ends (the span) stay where they are.
    gaps = np.diff(incl)
    room = np.minimum(gaps[:-1], gaps[1:])
    incl[1:-1] += np.random.default_rng(_REAL_BEAM_SEED).uniform(-0.3, 0.3, len(room)) * room
    return incl


def _mounting(name: int, yaw: float, calibrations: str) -> np.ndarray:
    """Rotation [3, 3] lidar -> vehicle of lidar ``name`` mounted at ``yaw`` (rad)."""
    if calibrations == "real":
        roll, pitch, dyaw = np.deg2rad(_REAL_TILT_DEG[name])
    elif name == protos.TOP:
        roll, pitch, dyaw = _SIMPLE_TOP_TILT
    else:  # "simple" side lidars are mounted level
        roll = pitch = dyaw = 0.0
    return rotation_rpy(roll, pitch, yaw + dyaw)


def make_lidars(preset: SynthPreset) -> list[LidarSpec]:
    """The five lidars with WOD-like mounting positions and fields of view."""
    top_incl = _top_inclinations(preset.top_rows, preset.calibrations)
    top = LidarSpec(
        name=protos.TOP,
        extrinsic=transform_matrix(_mounting(protos.TOP, 0.0, preset.calibrations), np.array([1.43, 0.0, 2.184])),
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
            extrinsic=transform_matrix(_mounting(name, yaw, preset.calibrations), np.array(xyz)),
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
