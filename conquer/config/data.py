"""Config sections of the voxel cache: the voxel grid and what ``conquer prepare`` keeps."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, Literal

from conquer.classes import CLASS_NAMES
from conquer.config.checks import check_choices
from conquer.errors import ConfigError
from conquer.files import sha256_json


@dataclass(frozen=True)
class VoxelConfig:
    """Point range, voxel grid and point channels: everything the voxel cache depends on."""

    SECTION: ClassVar[str] = "voxel"

    # x_min, y_min, z_min, x_max, y_max, z_max (m). Paper: [-75.2, 75.2] x [-75.2, 75.2] x [-2, 4].
    point_cloud_range: tuple[float, float, float, float, float, float] = (-75.2, -75.2, -2.0, 75.2, 75.2, 4.0)
    # Paper: 0.1 x 0.1 x 0.15 m (grid 1504 x 1504 x 40).
    voxel_size: tuple[float, float, float] = (0.1, 0.1, 0.15)
    # Released code (paper silent): at most 5 points averaged per voxel (MeanVFE).
    max_points_per_voxel: int = 5
    # Released code (paper silent): the points are shuffled before voxelising, in training
    # and evaluation alike (EFG config.yaml:41-42, 52-53, PointShuffle p 1.0), so a voxel with
    # more than ``max_points_per_voxel`` points keeps a uniform sample of them, not the first
    # in sensor order (one lidar, one return, the top rows). Seeded: by the frame id in
    # ``conquer prepare`` (the cached voxels), by (seed, epoch, frame) in training.
    shuffle_points: bool = True
    # Released code: both returns, all five lidars (paper silent).
    returns: tuple[int, ...] = (1, 2)
    # Released code: tanh(intensity) (paper silent); "none" keeps the raw value.
    intensity_transform: Literal["tanh", "none"] = "tanh"

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Voxel grid (nx, ny, nz)."""
        r, s = self.point_cloud_range, self.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / s[i])) for i in range(3))  # type: ignore[return-value]

    def fingerprint(self) -> str:
        """Stable hash of the fields that change a cache's voxels (12 hex digits)."""
        return sha256_json(dataclasses.asdict(self))[:12]

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        r, s = self.point_cloud_range, self.voxel_size
        if any(r[i + 3] <= r[i] for i in range(3)):
            raise ConfigError(f"voxel.point_cloud_range: each max must exceed its min, got {list(r)}")
        if any(x <= 0 for x in s):
            raise ConfigError(f"voxel.voxel_size: must be positive, got {list(s)}")
        for i, axis in enumerate("xyz"):
            n = (r[i + 3] - r[i]) / s[i]
            if abs(n - round(n)) > 1e-6:
                raise ConfigError(f"voxel: the {axis} range {r[i + 3] - r[i]:g} m is not a whole number of voxels")
        if self.max_points_per_voxel < 1:
            raise ConfigError("voxel.max_points_per_voxel: must be >= 1")
        if (not self.returns or any(x not in (1, 2) for x in self.returns)
                or len(set(self.returns)) != len(self.returns)):
            raise ConfigError(f"voxel.returns: must be [1], [2] or [1, 2], got {list(self.returns)}")


@dataclass(frozen=True)
class PrepareConfig:
    """What ``conquer prepare`` keeps besides voxels."""

    SECTION: ClassVar[str] = "prepare"

    # Released code: objects beyond 100.5 m are dropped at eval; we keep every label in
    # the cache and filter at use, so one cache serves any range.
    # GT database (for GT-Aug): classes and the minimum points of an object to be kept.
    gt_database_classes: tuple[str, ...] = ("Vehicle", "Pedestrian", "Cyclist")
    # Released code: min 5 points per sampled object.
    gt_database_min_points: int = 5
    # Each class (Vehicle, Pedestrian, Cyclist) is kept from every N-th frame of a segment
    # (by its index in the segment). Ours: every frame. The released code: vehicles from every
    # 4th frame, pedestrians from every 2nd, cyclists from all (create_data.py:305-315, by the
    # frame's index in the whole split: the same rule up to where each segment starts).
    gt_database_frame_step: tuple[int, int, int] = (1, 1, 1)
    # zstd level of the parquet files.
    compression_level: int = 3

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if len(self.gt_database_frame_step) != len(CLASS_NAMES) or min(self.gt_database_frame_step) < 1:
            raise ConfigError(f"prepare.gt_database_frame_step: one step >= 1 per class ({', '.join(CLASS_NAMES)}), "
                              f"got {list(self.gt_database_frame_step)}")
        bad = [c for c in self.gt_database_classes if c not in CLASS_NAMES]
        if bad:
            raise ConfigError(f"prepare.gt_database_classes: unknown class {bad[0]!r} "
                              f"(known: {', '.join(CLASS_NAMES)})")
