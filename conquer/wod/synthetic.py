"""Valid WOD v1 segments of synthetic scenes: the project's embedded default data.

Each segment is a TFRecord of real ``Frame`` protos: context with five laser
calibrations (TOP with 64-style non-uniform beam inclinations, four side lidars with
uniform ones), zlib-compressed range images (range, intensity, elongation, NLZ flag)
for both returns, the TOP range image pose (the ego moves during the sweep), camera
projections (zeros: there are no cameras), and laser labels with exact
``num_lidar_points_in_box`` and difficulty levels.

Range images are produced by ray casting a scene -- ground plane, Vehicles, Pedestrians
(in groups), Cyclists, poles, signs and walls -- along each pixel's ray exactly as the
official conversion maps pixels to rays, so reading the segment with the official
``frame_utils`` (or :mod:`conquer.wod.frame`) gives the ray-cast hit points back. Objects
move between frames; the ego drives straight at the preset speed.

Every object is ray cast as one or more oriented boxes, its surfaces. With the preset's
``shapes = "boxes"`` each object is a single box, which looks the same from the front and
the back. With ``"parts"`` a Vehicle is a lower body (full length and width, bonnet and
boot level) plus a narrower cabin set back so the bonnet is longer than the boot, and a
Cyclist is a narrow bike (full length, lower part) plus a rider over the front wheel
(front half, full height); the rest stay single boxes. The parts of an object fill its
box's extent, so its label box (that extent plus ``LABEL_MARGIN``) holds every point that
hits it. With ``traffic = "lanes"`` moving Vehicles and Cyclists drive along their side of
the road (right-hand traffic) instead of either way along it.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE
from conquer.ops.boxes import count_points_in_boxes
from conquer.wod import protos
from conquer.wod.frame import column_azimuths
from conquer.wod.geometry import rotation_rpy, transform_matrix
from conquer.wod.synth_presets import SynthPreset
from conquer.wod.tfrecord import RecordWriter

FRAME_INTERVAL_S = 0.1
#: Label boxes are the hit geometry enlarged by this much per side, so every point that
#: hits an object is inside its label box and ground points never are.
LABEL_MARGIN = 0.05
#: Objects float this far above the ground (ground points stay outside their boxes).
GROUND_CLEARANCE = 0.1
_CLUTTER = 0  # type code of unlabelled surfaces
_COLUMNS_PER_CHUNK = 32
#: Heading noise (rad) of road-aligned objects around their road / lane direction.
_HEADING_NOISE = 0.08


def _part_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parts of each type code, as fractions of the object's (length, width, height).

    Returns (offset [T, 2, 3], dims [T, 2, 3], used [T, 2]): up to two parts per type, the
    part centre in the object frame (+x the front) and its size. Types without an entry
    are one part filling the box.
    """
    n_types = max(TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_SIGN, _CLUTTER) + 1
    offset = np.zeros((n_types, 2, 3))
    dims = np.ones((n_types, 2, 3))
    used = np.zeros((n_types, 2), dtype=bool)
    used[:, 0] = True
    # Vehicle: body up to bonnet / boot level; cabin over [-0.4, 0.1] of the length, so
    # the bonnet (0.4 L) is four times the boot (0.1 L) and the front is visible.
    body_h, cabin = 0.52, (-0.4, 0.1)
    offset[TYPE_VEHICLE, 0] = (0.0, 0.0, -0.5 + body_h / 2)
    dims[TYPE_VEHICLE, 0] = (1.0, 1.0, body_h)
    offset[TYPE_VEHICLE, 1] = ((cabin[0] + cabin[1]) / 2, 0.0, body_h / 2)
    dims[TYPE_VEHICLE, 1] = (cabin[1] - cabin[0], 0.9, 1.0 - body_h)
    used[TYPE_VEHICLE, 1] = True
    # Cyclist: a narrow bike below the saddle; the rider sits over the front wheel.
    bike_h = 0.55
    offset[TYPE_CYCLIST, 0] = (0.0, 0.0, -0.5 + bike_h / 2)
    dims[TYPE_CYCLIST, 0] = (1.0, 0.5, bike_h)
    offset[TYPE_CYCLIST, 1] = (0.25, 0.0, 0.0)
    dims[TYPE_CYCLIST, 1] = (0.5, 1.0, 1.0)
    used[TYPE_CYCLIST, 1] = True
    return offset, dims, used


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
    sides = []
    for name, xyz, yaw in (
        (protos.FRONT, (4.07, 0.0, 0.69), 0.0),
        (protos.SIDE_LEFT, (3.24, 1.03, 0.98), np.pi / 2),
        (protos.SIDE_RIGHT, (3.24, -1.03, 0.98), -np.pi / 2),
        (protos.REAR, (-1.15, 0.0, 0.46), np.pi),
    ):
        sides.append(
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
        )
    return [top, *sides]


@dataclass
class Surfaces:
    """The boxes that are ray cast for a scene's objects (arrays over surfaces).

    Each object owns one or more surfaces, the surfaces of one object contiguous and
    ordered by owner; offsets are in the owner's frame, so they turn with its heading.
    """

    owner: np.ndarray  # [S] index of the owning object, ascending
    offset: np.ndarray  # [S, 3] surface centre relative to the owner's centre, owner frame
    dims: np.ndarray  # [S, 3] surface length, width, height


def object_surfaces(kind: np.ndarray, dims: np.ndarray, shapes: str) -> Surfaces:
    """Expand objects (kind [M], dims [M, 3]) into their surfaces for ``shapes``.

    "boxes" gives exactly the objects (offset 0, the same dims), so those presets' ray
    casts do not change; "parts" splits Vehicles and Cyclists (see :func:`_part_table`).
    """
    m = len(kind)
    if shapes == "boxes":
        return Surfaces(owner=np.arange(m), offset=np.zeros((m, 3)), dims=dims)
    if shapes != "parts":
        raise ValueError(f"unknown shapes {shapes!r} (known: boxes, parts)")
    frac_offset, frac_dims, used = _part_table()
    keep = used[kind]  # [M, 2]; row-major flattening keeps each owner's parts together
    owner = np.broadcast_to(np.arange(m)[:, None], keep.shape)[keep]
    return Surfaces(
        owner=owner,
        offset=frac_offset[kind][keep] * dims[owner],
        dims=frac_dims[kind][keep] * dims[owner],
    )


def place_surfaces(surfaces: Surfaces, center: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface centres [S, 3] and headings [S] from their owners' center [M, 3] and heading [M]."""
    h = heading[surfaces.owner]
    c, s = np.cos(h), np.sin(h)
    off = surfaces.offset
    turned = np.stack([c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1], off[:, 2]], axis=1)
    return center[surfaces.owner] + turned, h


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


_SIZE_RANGES = {  # (length, width, height) lo, hi; class-typical sizes
    TYPE_VEHICLE: ((3.9, 1.7, 1.4), (5.3, 2.1, 2.0)),
    TYPE_PEDESTRIAN: ((0.45, 0.45, 1.5), (0.8, 0.8, 1.9)),
    TYPE_CYCLIST: ((1.6, 0.5, 1.6), (1.9, 0.8, 1.9)),
}
_SPEEDS = {TYPE_VEHICLE: (4.0, 10.0), TYPE_PEDESTRIAN: (0.8, 1.6), TYPE_CYCLIST: (3.0, 6.0)}


def lane_heading(road_heading: float, xy: np.ndarray) -> np.ndarray:
    """Driving direction [N] at BEV positions ``xy`` [N, 2] (world, ego start at the origin).

    Right-hand traffic on a road whose axis runs through the ego start along
    ``road_heading``: the right side (signed lateral offset < 0) drives the ego's way, the
    left side is oncoming.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    lateral = np.cos(road_heading) * xy[:, 1] - np.sin(road_heading) * xy[:, 0]
    return np.where(lateral < 0, road_heading, road_heading + np.pi)


class _Placer:
    """Rejection sampling of non-overlapping BEV discs inside the scene annulus."""

    def __init__(self, rng: np.random.Generator, preset: SynthPreset, nlz: np.ndarray | None, ego_heading: float):
        self.rng, self.preset = rng, preset
        self.ego_dir = np.array([np.cos(ego_heading), np.sin(ego_heading)])
        self.xy: list[np.ndarray] = []
        self.r: list[float] = []
        self.nlz_box = None if nlz is None else (nlz.min(axis=0) - 1.0, nlz.max(axis=0) + 1.0)

    def free(self, xy: np.ndarray, radius: float) -> bool:
        if self.nlz_box is not None and np.all(xy >= self.nlz_box[0]) and np.all(xy <= self.nlz_box[1]):
            return False
        # Keep the ego's lane clear (it drives ~30 m ahead within a segment).
        along = float(xy @ self.ego_dir)
        lateral = abs(float(xy[0] * self.ego_dir[1] - xy[1] * self.ego_dir[0]))
        if -6.0 < along < 40.0 and lateral < 2.0 + radius:
            return False
        if not self.xy:
            return True
        d = np.linalg.norm(np.asarray(self.xy) - xy, axis=1)
        return bool(np.all(d > np.asarray(self.r) + radius))

    def sample(self, radius: float, around: np.ndarray | None = None, spread: float = 0.0) -> np.ndarray | None:
        p = self.preset
        for _ in range(200):
            if around is None:
                dist = np.sqrt(self.rng.uniform(p.min_distance**2, p.scene_radius**2))
                ang = self.rng.uniform(-np.pi, np.pi)
                xy = np.array([dist * np.cos(ang), dist * np.sin(ang)])
            else:
                xy = around + self.rng.uniform(-spread, spread, size=2)
                if not (p.min_distance <= np.linalg.norm(xy) <= p.scene_radius):
                    continue
            if self.free(xy, radius):
                self.xy.append(xy)
                self.r.append(radius)
                return xy
        return None


def make_scene(preset: SynthPreset, rng: np.random.Generator, segment: str) -> Scene:
    """Sample one segment's scene (object layout, sizes, motions, clutter, NLZ)."""
    nlz = None
    if preset.nlz_size > 0:
        # Behind the ego, off its path, so it never covers the objects' region much.
        cx, cy = -preset.scene_radius * 0.5, rng.choice([-1.0, 1.0]) * preset.scene_radius * 0.4
        h = preset.nlz_size / 2
        nlz = np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])
    road_heading = float(rng.uniform(-np.pi, np.pi))  # the ego and most traffic follow one road axis
    placer = _Placer(rng, preset, nlz, road_heading)
    rows: list[tuple] = []  # (kind, x, y, l, w, h, heading, vx, vy, intensity, porous)

    def add(kind: int, xy: np.ndarray, dims: np.ndarray, heading: float, speed: float, porous: bool) -> None:
        v = speed * np.array([np.cos(heading), np.sin(heading)])
        rows.append((kind, xy[0], xy[1], *dims, heading, *v, rng.uniform(0.05, 0.6), porous))

    def road_aligned() -> float:
        base = road_heading + rng.choice([0.0, np.pi])
        if rng.random() < 0.2:  # parking-lot style: any heading
            return float(rng.uniform(-np.pi, np.pi))
        return float(base + rng.normal(0.0, _HEADING_NOISE))

    def moving(kind: int) -> float:
        return float(rng.uniform(*_SPEEDS[kind])) if rng.random() < preset.moving_fraction else 0.0

    def traffic(kind: int, xy: np.ndarray) -> tuple[float, float]:
        """(heading, speed) of a Vehicle or Cyclist at ``xy``."""
        if preset.traffic == "random":
            heading = road_aligned()  # before the speed, so these presets keep their rng draws
            return heading, moving(kind)
        speed = moving(kind)  # "lanes" (SynthPreset checked the value)
        if speed == 0.0:
            return road_aligned(), speed
        return float(lane_heading(road_heading, xy)[0] + rng.normal(0.0, _HEADING_NOISE)), speed

    def sized(kind: int) -> np.ndarray:
        lo, hi = _SIZE_RANGES[kind]
        return rng.uniform(lo, hi)

    for _ in range(rng.integers(preset.vehicles[0], preset.vehicles[1] + 1)):
        dims = sized(TYPE_VEHICLE)
        xy = placer.sample(np.hypot(dims[0], dims[1]) / 2 + 0.3)
        if xy is not None:
            add(TYPE_VEHICLE, xy, dims, *traffic(TYPE_VEHICLE, xy), False)
    n_ped = rng.integers(preset.pedestrians[0], preset.pedestrians[1] + 1)
    while n_ped > 0:
        group = int(min(n_ped, rng.integers(1, preset.max_group_size + 1)))
        n_ped -= group
        anchor = placer.sample(0.7)
        if anchor is None:
            continue
        heading = float(rng.uniform(-np.pi, np.pi))
        speed = moving(TYPE_PEDESTRIAN)  # a group walks together
        members = [anchor]
        for _ in range(group - 1):
            xy = placer.sample(0.7, around=anchor, spread=1.8)
            if xy is not None:
                members.append(xy)
        for xy in members:
            add(TYPE_PEDESTRIAN, xy, sized(TYPE_PEDESTRIAN), heading + rng.normal(0, 0.3), speed, True)
    for _ in range(rng.integers(preset.cyclists[0], preset.cyclists[1] + 1)):
        dims = sized(TYPE_CYCLIST)
        xy = placer.sample(np.hypot(dims[0], dims[1]) / 2 + 0.3)
        if xy is not None:
            add(TYPE_CYCLIST, xy, dims, *traffic(TYPE_CYCLIST, xy), True)
    for i in range(preset.poles + preset.signs):
        xy = placer.sample(0.5)
        if xy is not None:
            kind = TYPE_SIGN if i < preset.signs else _CLUTTER
            add(kind, xy, np.array([0.3, 0.3, rng.uniform(2.5, 4.5)]), float(rng.uniform(-np.pi, np.pi)), 0.0, True)
    for _ in range(preset.walls):
        length = rng.uniform(8.0, 20.0)
        xy = placer.sample(length / 2 + 0.5)
        if xy is not None:
            add(_CLUTTER, xy, np.array([length, 0.4, rng.uniform(2.0, 4.0)]), road_aligned(), 0.0, False)

    arr = np.array([r[:10] for r in rows], dtype=np.float64).reshape(-1, 10)
    kind = arr[:, 0].astype(np.int64)
    dims = arr[:, 3:6]
    center = np.stack([arr[:, 1], arr[:, 2], dims[:, 2] / 2 + GROUND_CLEARANCE], axis=1)
    ids = [f"{segment[:8]}_{i:04d}" for i in range(len(rows))]
    return Scene(
        kind=kind,
        center=center,
        dims=dims,
        heading=arr[:, 6],
        velocity=arr[:, 7:9],
        intensity=arr[:, 9],
        porous=np.array([r[10] for r in rows], dtype=bool),
        ids=ids,
        ego_start=np.array([0.0, 0.0, road_heading]),
        ego_speed=preset.ego_speed,
        nlz=nlz,
        surfaces=object_surfaces(kind, dims, preset.shapes),
    )


def ego_pose(scene: Scene, t: np.ndarray) -> np.ndarray:
    """Ego (x, y, yaw) in the world at times ``t`` [K] -> [K, 3]; straight at constant speed."""
    t = np.asarray(t, dtype=np.float64)
    yaw = np.full_like(t, scene.ego_start[2])
    x = scene.ego_start[0] + scene.ego_speed * t * np.cos(yaw)
    y = scene.ego_start[1] + scene.ego_speed * t * np.sin(yaw)
    return np.stack([x, y, yaw], axis=-1)


def _pose_matrix(xyyaw: np.ndarray) -> np.ndarray:
    return transform_matrix(rotation_rpy(0.0, 0.0, xyyaw[2]), np.array([xyyaw[0], xyyaw[1], 0.0]))


def raycast(
    origins: np.ndarray,
    dirs: np.ndarray,
    center: np.ndarray,
    half: np.ndarray,
    heading: np.ndarray,
) -> np.ndarray:
    """Entry distance of each ray into each oriented box ([R, M], inf for a miss).

    Slab test in each box's frame; rays are unit vectors, so the distance is the range.
    """
    c, s = np.cos(heading), np.sin(heading)
    rel = origins[:, None, :] - center[None]
    ox = rel[..., 0] * c + rel[..., 1] * s
    oy = -rel[..., 0] * s + rel[..., 1] * c
    oz = rel[..., 2]
    dx = dirs[:, None, 0] * c + dirs[:, None, 1] * s
    dy = -dirs[:, None, 0] * s + dirs[:, None, 1] * c
    dz = np.broadcast_to(dirs[:, None, 2], ox.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.full(ox.shape, -np.inf)
        far = np.full(ox.shape, np.inf)
        for o, d, h in ((ox, dx, half[:, 0]), (oy, dy, half[:, 1]), (oz, dz, half[:, 2])):
            t1 = (-h - o) / d
            t2 = (h - o) / d
            near = np.maximum(near, np.minimum(t1, t2))
            far = np.minimum(far, np.maximum(t1, t2))
    hit = (near <= far) & (near > 1e-6)
    return np.where(hit, near, np.inf)


@dataclass
class RenderedLidar:
    """One lidar's two range images [H, W, 4] and, for TOP, the pixel pose [H, W, 6]."""

    returns: tuple[np.ndarray, np.ndarray]
    pixel_pose: np.ndarray | None
    hit_points: list[np.ndarray]  # per return, [N, 3] exact hit points (frame vehicle coords)
    hit_owner: list[np.ndarray]  # per return, [N] index of the object hit, -1 for the ground


def render_lidar(
    lidar: LidarSpec,
    scene: Scene,
    objects_now: tuple[np.ndarray, np.ndarray],
    frame_time: float,
    preset: SynthPreset,
    rng: np.random.Generator,
) -> RenderedLidar:
    """Ray-cast one lidar for the frame at ``frame_time``.

    ``objects_now`` holds the objects' centres [M, 3] and headings [M] in the frame's
    vehicle coordinates; their surfaces are ray cast and a hit is reported as its owner's.
    """
    center, heading = place_surfaces(scene.surfaces, *objects_now)
    owner = scene.surfaces.owner
    half = scene.surfaces.dims / 2.0
    h, w = lidar.rows, lidar.cols
    incl = lidar.row_inclinations()
    az = column_azimuths(lidar.extrinsic, w)
    # Ray directions in the lidar frame, [H, W, 3], as the official conversion maps pixels.
    d_local = np.stack(
        [
            np.cos(az)[None, :] * np.cos(incl)[:, None],
            np.sin(az)[None, :] * np.cos(incl)[:, None],
            np.broadcast_to(np.sin(incl)[:, None], (h, w)),
        ],
        axis=-1,
    )
    d_vehicle = d_local @ lidar.extrinsic[:3, :3].T
    o_vehicle = np.broadcast_to(lidar.extrinsic[:3, 3], (h, w, 3))
    pixel_pose = None
    if lidar.name == protos.TOP:
        # The sweep is centred on the frame time; each column is captured at its own time.
        col_t = frame_time + (np.arange(w) / w - 0.5) * FRAME_INTERVAL_S
        poses = ego_pose(scene, col_t)  # [W, 3]
        pixel_pose = np.zeros((h, w, 6), dtype=np.float32)
        pixel_pose[..., 2] = poses[None, :, 2]
        pixel_pose[..., 3] = poses[None, :, 0]
        pixel_pose[..., 4] = poses[None, :, 1]
        world_to_frame = np.linalg.inv(_pose_matrix(ego_pose(scene, np.array([frame_time]))[0]))
        # Rays at pixel time, expressed in the frame's vehicle coordinates.
        pp = pixel_pose.astype(np.float64)
        rot = rotation_rpy(pp[..., 0], pp[..., 1], pp[..., 2])  # [H, W, 3, 3]
        o_world = np.einsum("hwij,hwj->hwi", rot, o_vehicle) + pp[..., 3:6]
        d_world = np.einsum("hwij,hwj->hwi", rot, d_vehicle)
        o_vehicle = o_world @ world_to_frame[:3, :3].T + world_to_frame[:3, 3]
        d_vehicle = d_world @ world_to_frame[:3, :3].T

    origins = o_vehicle.reshape(-1, 3)
    dirs = d_vehicle.reshape(-1, 3)
    n = len(dirs)
    first = np.full(n, np.inf)
    first_idx = np.full(n, -2, dtype=np.int64)  # -2 none, -1 ground, k object (surfaces' owner)
    second = np.full(n, np.inf)
    second_idx = np.full(n, -2, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ground = np.where(dirs[:, 2] < -1e-9, -origins[:, 2] / dirs[:, 2], np.inf)

    # Angular culling: each column chunk only tests surfaces in its azimuth sector.
    box_rel = center[:, :2] - lidar.extrinsic[:2, 3]
    box_dist = np.linalg.norm(box_rel, axis=1)
    box_az = np.arctan2(box_rel[:, 1], box_rel[:, 0])
    box_radius = np.hypot(half[:, 0], half[:, 1]) + 0.2
    box_halfwidth = np.arcsin(np.clip(box_radius / np.maximum(box_dist, 1e-6), 0.0, 1.0))
    in_range = box_dist - box_radius < lidar.max_range
    ray_az = np.arctan2(dirs[:, 1], dirs[:, 0]).reshape(h, w)
    flat_idx = np.arange(n).reshape(h, w)
    for c0 in range(0, w, _COLUMNS_PER_CHUNK):
        chunk_az = ray_az[:, c0 : c0 + _COLUMNS_PER_CHUNK]
        ref = chunk_az[0, 0]
        dev = np.angle(np.exp(1j * (chunk_az - ref)))
        mid = ref + (dev.max() + dev.min()) / 2
        spread = (dev.max() - dev.min()) / 2
        gap = np.abs(np.angle(np.exp(1j * (box_az - mid))))
        cand = np.flatnonzero(in_range & ((gap <= spread + box_halfwidth + 0.02) | (box_dist <= box_radius)))
        idx = flat_idx[:, c0 : c0 + _COLUMNS_PER_CHUNK].reshape(-1)
        t_obj = (
            raycast(origins[idx], dirs[idx], center[cand], half[cand], heading[cand])
            if len(cand)
            else np.zeros((len(idx), 0))
        )
        t_obj, cand_owner = _nearest_per_owner(t_obj, owner[cand])
        t_all = np.concatenate([ground[idx, None], t_obj], axis=1)  # column 0 = ground
        surf_ids = np.concatenate([[-1], cand_owner])
        order = np.argsort(t_all, axis=1)[:, :2]
        rows_ = np.arange(len(idx))
        first[idx] = t_all[rows_, order[:, 0]]
        first_idx[idx] = surf_ids[order[:, 0]]
        if t_all.shape[1] > 1:
            second[idx] = t_all[rows_, order[:, 1]]
            second_idx[idx] = surf_ids[order[:, 1]]

    # Field of view and maximum range.
    rel_az = np.angle(np.exp(1j * (np.arctan2(d_local[..., 1], d_local[..., 0])))).reshape(-1)
    visible = np.abs(rel_az) <= lidar.half_fov
    ok1 = visible & np.isfinite(first) & (first <= lidar.max_range)
    first_idx = np.where(ok1, first_idx, -2)
    porous_first = np.zeros(n, dtype=bool)
    objs = first_idx >= 0
    porous_first[objs] = scene.porous[first_idx[objs]]
    ok2 = ok1 & porous_first & (rng.random(n) < preset.second_return_prob) & np.isfinite(second)
    ok2 &= second <= lidar.max_range

    images, hits, owners = [], [], []
    for ret, (t, sid, ok) in enumerate(((first, first_idx, ok1), (second, second_idx, ok2))):
        img = np.zeros((n, 4), dtype=np.float32)
        img[:, 3] = -1.0  # NLZ flag: -1 outside any no-label zone
        rng_noisy = t[ok] + rng.normal(0.0, preset.range_noise, size=int(ok.sum()))
        img[ok, 0] = rng_noisy
        base = np.where(sid[ok] >= 0, scene.intensity[np.maximum(sid[ok], 0)], 0.08)
        img[ok, 1] = np.clip(base * (0.6 if ret else 1.0) + rng.normal(0.0, 0.02, int(ok.sum())), 0.0, None)
        img[ok, 2] = np.clip(rng.normal(0.05, 0.03, int(ok.sum())) + 0.2 * ret, 0.0, 1.5)
        r32 = img[ok, 0].astype(np.float64)
        pts = origins[ok] + dirs[ok] * r32[:, None]
        if scene.nlz is not None:
            img[ok, 3] = np.where(_in_nlz(scene, pts, frame_time), 1.0, -1.0)
        images.append(img.reshape(h, w, 4))
        hits.append(pts)
        owners.append(sid[ok])
    return RenderedLidar((images[0], images[1]), pixel_pose, hits, owners)


def _nearest_per_owner(t: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance into each owner's union of surfaces.

    ``t`` [R, C] distances to C surfaces whose ``owner`` [C] ascends -> ([R, K], [K]) over
    the K distinct owners. Collapsing parts first keeps the second return on the next
    object behind, as with one box per object, rather than on another part of the same.
    """
    if t.shape[1] == 0:
        return t, owner
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    return np.minimum.reduceat(t, starts, axis=1), owner[starts]


def _in_nlz(scene: Scene, pts_frame: np.ndarray, frame_time: float) -> np.ndarray:
    pose = _pose_matrix(ego_pose(scene, np.array([frame_time]))[0])
    world = pts_frame @ pose[:3, :3].T + pose[:3, 3]
    lo, hi = scene.nlz.min(axis=0), scene.nlz.max(axis=0)
    return np.all((world[:, :2] >= lo) & (world[:, :2] <= hi), axis=1)


def _matrix_float_bytes(array: np.ndarray) -> bytes:
    m = protos.MatrixFloat()
    m.data.extend(array.reshape(-1).astype(np.float32).tolist())
    m.shape.dims.extend(array.shape)
    return zlib.compress(m.SerializeToString(), 6)


def _camera_projection_bytes(h: int, w: int) -> bytes:
    m = protos.MatrixInt32()
    m.data.extend([0] * (h * w * 6))
    m.shape.dims.extend([h, w, 6])
    return zlib.compress(m.SerializeToString(), 6)


def render_frame(
    scene: Scene,
    lidars: list[LidarSpec],
    segment: str,
    frame_index: int,
    start_micros: int,
    preset: SynthPreset,
    rng: np.random.Generator,
    stats=None,
) -> tuple[bytes, dict]:
    """Render and serialize frame ``frame_index`` of a segment.

    Returns ``(serialized Frame, truth)`` where truth holds the exact hit points, the
    label arrays the frame encodes and the labelled object each point hit (used by the
    round-trip tests).
    """
    t = frame_index * FRAME_INTERVAL_S
    pose_xyyaw = ego_pose(scene, np.array([t]))[0]
    pose = _pose_matrix(pose_xyyaw)
    world_to_frame = np.linalg.inv(pose)
    # Object states at the frame time, in the frame's vehicle coordinates.
    center_w = scene.center.copy()
    center_w[:, :2] += scene.velocity * t
    center = center_w @ world_to_frame[:3, :3].T + world_to_frame[:3, 3]
    heading = np.angle(np.exp(1j * (scene.heading - pose_xyyaw[2])))

    frame = protos.Frame()
    frame.context.name = segment
    frame.timestamp_micros = start_micros + int(round(t * 1e6))
    frame.pose.transform.extend(pose.reshape(-1).tolist())
    if stats is not None:
        frame.context.stats.CopyFrom(stats)
    # Truth in the reader's order: by return, then lidar name.
    hits_by_return: list[list[np.ndarray]] = [[], []]
    owner_by_return: list[list[np.ndarray]] = [[], []]
    for lidar in sorted(lidars, key=lambda spec: spec.name):
        calib = frame.context.laser_calibrations.add()
        calib.name = lidar.name
        if lidar.beam_inclinations is not None:
            calib.beam_inclinations.extend(lidar.beam_inclinations.tolist())
        calib.beam_inclination_min = lidar.inclination_min
        calib.beam_inclination_max = lidar.inclination_max
        calib.extrinsic.transform.extend(lidar.extrinsic.reshape(-1).tolist())
        rendered = render_lidar(lidar, scene, (center, heading), t, preset, rng)
        laser = frame.lasers.add()
        laser.name = lidar.name
        cam = _camera_projection_bytes(lidar.rows, lidar.cols)
        for ri, image in zip((laser.ri_return1, laser.ri_return2), rendered.returns):
            ri.range_image_compressed = _matrix_float_bytes(image)
            ri.camera_projection_compressed = cam
        if rendered.pixel_pose is not None:
            laser.ri_return1.range_image_pose_compressed = _matrix_float_bytes(rendered.pixel_pose)
        for ret in range(2):
            hits_by_return[ret].append(rendered.hit_points[ret])
            owner_by_return[ret].append(rendered.hit_owner[ret])
    if scene.nlz is not None:
        zone = frame.no_label_zones.add()
        zone.x.extend(scene.nlz[:, 0].tolist())
        zone.y.extend(scene.nlz[:, 1].tolist())
        zone.id = f"{segment[:8]}_nlz"

    # Labels: every Vehicle / Pedestrian / Cyclist / Sign, with exact point counts.
    labelled = np.flatnonzero(scene.kind != _CLUTTER)
    dims = scene.dims[labelled] + 2 * LABEL_MARGIN
    boxes = np.concatenate([center[labelled], dims, heading[labelled, None]], axis=1)
    hits = np.concatenate(hits_by_return[0] + hits_by_return[1])
    hit_owner = np.concatenate(owner_by_return[0] + owner_by_return[1])
    label_row = np.full(len(scene.kind), -1)
    label_row[labelled] = np.arange(len(labelled))
    counts = count_points_in_boxes(hits, boxes)
    vel_frame = np.concatenate([scene.velocity[labelled], np.zeros((len(labelled), 1))], axis=1)
    vel_frame = vel_frame @ world_to_frame[:3, :3].T
    difficulty = np.where(
        (counts <= 5) | ((counts <= 20) & (rng.random(len(labelled)) < 0.25)),
        protos.LEVEL_2,
        protos.DIFFICULTY_UNKNOWN,
    )
    for k, obj in enumerate(labelled):
        lab = frame.laser_labels.add()
        b = lab.box
        b.center_x, b.center_y, b.center_z = boxes[k, :3].tolist()
        b.length, b.width, b.height, b.heading = boxes[k, 3:7].tolist()
        lab.metadata.speed_x, lab.metadata.speed_y = vel_frame[k, :2].tolist()
        lab.type = int(scene.kind[obj])
        lab.id = scene.ids[obj]
        lab.num_lidar_points_in_box = int(counts[k])
        lab.detection_difficulty_level = int(difficulty[k])
        lab.tracking_difficulty_level = int(difficulty[k])
    truth = {
        "hit_points": hits,
        "boxes": boxes,
        "type": scene.kind[labelled],
        "num_points": counts,
        # Row of ``boxes`` of the labelled object each hit point is on, -1 for the ground or clutter.
        "hit_label": np.where(hit_owner >= 0, label_row[np.maximum(hit_owner, 0)], -1),
    }
    return frame.SerializeToString(), truth


def segment_name(rng: np.random.Generator) -> str:
    """A WOD-style context name: ``<20 digits>_<start>_000_<end>_000``."""
    digits = "".join(str(d) for d in rng.integers(0, 10, size=20))
    start = int(rng.integers(100, 9000))
    return f"{digits}_{start}_000_{start + 20}_000"


def segment_path(out_dir: str | Path, name: str) -> Path:
    """WOD's file naming: ``segment-<context name>_with_camera_labels.tfrecord``."""
    return Path(out_dir) / f"segment-{name}_with_camera_labels.tfrecord"


def write_segment(out_dir: str | Path, preset: SynthPreset, frames: int, seed: int) -> tuple[Path, bool]:
    """Write one synthetic segment (``frames`` frames at 10 Hz).

    Returns ``(path, written)``; a complete segment already at ``path`` (same seed, same
    frame count) is kept and ``written`` is False, so an interrupted ``synth`` resumes.
    """
    if frames < 1:
        raise ValueError("frames must be >= 1")
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    path = segment_path(out_dir, name)
    if path.exists():
        from conquer.wod.tfrecord import count_records

        if count_records(path) == frames:
            return path, False
    scene = make_scene(preset, rng, name)
    lidars = make_lidars(preset)
    start_micros = 1_550_000_000_000_000 + int(rng.integers(0, 10**12))
    stats = protos.Context().stats
    stats.time_of_day, stats.location, stats.weather = "Day", "location_synthetic", "sunny"
    for code in (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_SIGN):
        oc = stats.laser_object_counts.add()
        oc.type, oc.count = code, int((scene.kind == code).sum())
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with RecordWriter(path) as writer:
        for i in range(frames):
            record, _ = render_frame(scene, lidars, name, i, start_micros, preset, rng, stats)
            writer.write(record)
    return path, True


def segment_seed(seed: int, index: int) -> int:
    """Seed of segment ``index`` of a ``synth --seed seed`` run (independent of worker count)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _write_one(args: tuple) -> tuple[str, bool]:
    out_dir, preset, frames, seed = args
    path, written = write_segment(out_dir, preset, frames, seed)
    return str(path), written


def synthesize(
    out_dir: str | Path,
    segments: int,
    frames: int,
    preset: SynthPreset,
    seed: int = 0,
    workers: int = 1,
    on_segment=None,
) -> list[Path]:
    """Write ``segments`` segments of ``frames`` frames each into ``out_dir``, in parallel."""
    if segments < 1 or frames < 1:
        raise ValueError("segments and frames must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(out, preset, frames, segment_seed(seed, i)) for i in range(segments)]
    paths: list[Path] = []
    if workers <= 1 or segments == 1:
        results = map(_write_one, jobs)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=min(workers, segments), mp_context=mp.get_context("spawn"))
        results = pool.map(_write_one, jobs)
    try:
        for path, written in results:
            paths.append(Path(path))
            if on_segment:
                on_segment(path, written)
    finally:
        if workers > 1 and segments > 1:
            pool.shutdown(wait=True, cancel_futures=True)
    return paths
