"""One segment's scene at t = 0: the objects' layout, sizes, motions, clutter and NLZ.

A scene holds Vehicles, Pedestrians (in groups), Cyclists, poles, signs and walls on a
ground plane. The ego and most traffic follow one road axis through the ego start. With
``traffic = "lanes"`` moving Vehicles and Cyclists drive along their side of the road
(right-hand traffic) instead of either way along it.

Every random draw happens in a fixed order (the NLZ side, the road heading, then
Vehicles, Pedestrians, Cyclists, poles and signs, walls), so a seed gives the same scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE
from conquer.synth.placer import Placer
from conquer.synth.presets import SynthPreset
from conquer.synth.surfaces import CLUTTER, Surfaces, object_surfaces

#: Objects float this far above the ground (ground points stay outside their boxes).
GROUND_CLEARANCE = 0.1
#: Heading noise (rad) of road-aligned objects around their road / lane direction.
_HEADING_NOISE = 0.08
_SIZE_RANGES = {  # (length, width, height) lo, hi; class-typical sizes
    TYPE_VEHICLE: ((3.9, 1.7, 1.4), (5.3, 2.1, 2.0)),
    TYPE_PEDESTRIAN: ((0.45, 0.45, 1.5), (0.8, 0.8, 1.9)),
    TYPE_CYCLIST: ((1.6, 0.5, 1.6), (1.9, 0.8, 1.9)),
}
_SPEEDS = {TYPE_VEHICLE: (4.0, 10.0), TYPE_PEDESTRIAN: (0.8, 1.6), TYPE_CYCLIST: (3.0, 6.0)}


@dataclass
class Scene:
    """All objects of a segment in world coordinates at t = 0 (arrays over objects)."""

    kind: np.ndarray  # [M] WOD type code, 0 for unlabelled clutter
    center: np.ndarray  # [M, 3] hit-box centre
    dims: np.ndarray  # [M, 3] hit-box length, width, height
    heading: np.ndarray  # [M]
    velocity: np.ndarray  # [M, 2] world m/s
    intensity: np.ndarray  # [M]
    porous: np.ndarray  # [M] bool: lets a second return through
    ids: list[str]
    ego_start: np.ndarray  # [3] x, y, yaw
    ego_speed: float
    nlz: np.ndarray | None  # [4, 2] world polygon, or None
    surfaces: Surfaces  # the boxes ray cast for the objects, from kind and dims


def lane_heading(road_heading: float, xy: np.ndarray) -> np.ndarray:
    """Driving direction [N] at BEV positions ``xy`` [N, 2] (world, ego start at the origin).

    Right-hand traffic on a road whose axis runs through the ego start along
    ``road_heading``: the right side (signed lateral offset < 0) drives the ego's way, the
    left side is oncoming.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    lateral = np.cos(road_heading) * xy[:, 1] - np.sin(road_heading) * xy[:, 0]
    return np.where(lateral < 0, road_heading, road_heading + np.pi)


def _no_label_zone(preset: SynthPreset, rng: np.random.Generator) -> np.ndarray | None:
    """The NLZ square [4, 2] (world), or None when the preset has none."""
    if not preset.nlz_size > 0:
        return None
    # Behind the ego, off its path, so it never covers the objects' region much.
    cx, cy = -preset.scene_radius * 0.5, rng.choice([-1.0, 1.0]) * preset.scene_radius * 0.4
    h = preset.nlz_size / 2
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


class _SceneBuilder:
    """Draws a scene's objects class by class; each ``add_*`` keeps its random draw order."""

    def __init__(self, preset: SynthPreset, rng: np.random.Generator, nlz: np.ndarray | None, road_heading: float):
        self.preset, self.rng, self.nlz, self.road_heading = preset, rng, nlz, road_heading
        self.placer = Placer(rng, preset, nlz, road_heading)
        self.rows: list[tuple] = []  # (kind, x, y, l, w, h, heading, vx, vy, intensity, porous)

    def add(self, kind: int, xy: np.ndarray, dims: np.ndarray, heading: float, speed: float, porous: bool) -> None:
        """Record one object; its intensity is drawn last."""
        v = speed * np.array([np.cos(heading), np.sin(heading)])
        self.rows.append((kind, xy[0], xy[1], *dims, heading, *v, self.rng.uniform(0.05, 0.6), porous))

    def road_aligned(self) -> float:
        """Along the road axis either way, with noise; 20% any heading."""
        base = self.road_heading + self.rng.choice([0.0, np.pi])
        if self.rng.random() < 0.2:  # parking-lot style: any heading
            return float(self.rng.uniform(-np.pi, np.pi))
        return float(base + self.rng.normal(0.0, _HEADING_NOISE))

    def moving(self, kind: int) -> float:
        """Speed of an object of ``kind``: 0 unless it is one of the moving fraction."""
        rng = self.rng
        return float(rng.uniform(*_SPEEDS[kind])) if rng.random() < self.preset.moving_fraction else 0.0

    def traffic(self, kind: int, xy: np.ndarray) -> tuple[float, float]:
        """(heading, speed) of a Vehicle or Cyclist at ``xy``."""
        if self.preset.traffic == "random":
            heading = self.road_aligned()  # before the speed, so these presets keep their rng draws
            return heading, self.moving(kind)
        speed = self.moving(kind)  # "lanes" (SynthPreset checked the value)
        if speed == 0.0:
            return self.road_aligned(), speed
        return float(lane_heading(self.road_heading, xy)[0] + self.rng.normal(0.0, _HEADING_NOISE)), speed

    def sized(self, kind: int) -> np.ndarray:
        """(length, width, height) [3] of an object of ``kind``."""
        lo, hi = _SIZE_RANGES[kind]
        return self.rng.uniform(lo, hi)

    def add_road_users(self, kind: int, count: tuple[int, int], porous: bool) -> None:
        """Vehicles or Cyclists: ``count`` (inclusive range) of them, placed one by one."""
        for _ in range(self.rng.integers(count[0], count[1] + 1)):
            dims = self.sized(kind)
            xy = self.placer.sample(np.hypot(dims[0], dims[1]) / 2 + 0.3)
            if xy is not None:
                self.add(kind, xy, dims, *self.traffic(kind, xy), porous)

    def add_pedestrians(self) -> None:
        """Pedestrians in groups that stand together and walk the same way."""
        rng, preset = self.rng, self.preset
        n_ped = rng.integers(preset.pedestrians[0], preset.pedestrians[1] + 1)
        while n_ped > 0:
            group = int(min(n_ped, rng.integers(1, preset.max_group_size + 1)))
            n_ped -= group
            anchor = self.placer.sample(0.7)
            if anchor is None:
                continue
            heading = float(rng.uniform(-np.pi, np.pi))
            speed = self.moving(TYPE_PEDESTRIAN)  # a group walks together
            members = [anchor]
            for _ in range(group - 1):
                xy = self.placer.sample(0.7, around=anchor, spread=1.8)
                if xy is not None:
                    members.append(xy)
            for xy in members:
                self.add(TYPE_PEDESTRIAN, xy, self.sized(TYPE_PEDESTRIAN), heading + rng.normal(0, 0.3), speed, True)

    def add_poles_and_signs(self) -> None:
        """Labelled signs first, then unlabelled poles: thin, tall, standing still."""
        rng, preset = self.rng, self.preset
        for i in range(preset.poles + preset.signs):
            xy = self.placer.sample(0.5)
            if xy is not None:
                kind = TYPE_SIGN if i < preset.signs else CLUTTER
                dims = np.array([0.3, 0.3, rng.uniform(2.5, 4.5)])
                self.add(kind, xy, dims, float(rng.uniform(-np.pi, np.pi)), 0.0, True)

    def add_walls(self) -> None:
        """Unlabelled walls along the road, opaque to second returns."""
        rng = self.rng
        for _ in range(self.preset.walls):
            length = rng.uniform(8.0, 20.0)
            xy = self.placer.sample(length / 2 + 0.5)
            if xy is not None:
                self.add(CLUTTER, xy, np.array([length, 0.4, rng.uniform(2.0, 4.0)]), self.road_aligned(), 0.0, False)

    def scene(self, segment: str) -> Scene:
        """The objects added so far as a :class:`Scene` of segment ``segment``."""
        rows = self.rows
        arr = np.array([r[:10] for r in rows], dtype=np.float64).reshape(-1, 10)
        kind = arr[:, 0].astype(np.int64)
        dims = arr[:, 3:6]
        center = np.stack([arr[:, 1], arr[:, 2], dims[:, 2] / 2 + GROUND_CLEARANCE], axis=1)
        return Scene(
            kind=kind,
            center=center,
            dims=dims,
            heading=arr[:, 6],
            velocity=arr[:, 7:9],
            intensity=arr[:, 9],
            porous=np.array([r[10] for r in rows], dtype=bool),
            ids=[f"{segment[:8]}_{i:04d}" for i in range(len(rows))],
            ego_start=np.array([0.0, 0.0, self.road_heading]),
            ego_speed=self.preset.ego_speed,
            nlz=self.nlz,
            surfaces=object_surfaces(kind, dims, self.preset.shapes),
        )


def make_scene(preset: SynthPreset, rng: np.random.Generator, segment: str) -> Scene:
    """Sample one segment's scene (object layout, sizes, motions, clutter, NLZ)."""
    nlz = _no_label_zone(preset, rng)
    road_heading = float(rng.uniform(-np.pi, np.pi))  # the ego and most traffic follow one road axis
    builder = _SceneBuilder(preset, rng, nlz, road_heading)
    builder.add_road_users(TYPE_VEHICLE, preset.vehicles, porous=False)
    builder.add_pedestrians()
    builder.add_road_users(TYPE_CYCLIST, preset.cyclists, porous=True)
    builder.add_poles_and_signs()
    builder.add_walls()
    return builder.scene(segment)
