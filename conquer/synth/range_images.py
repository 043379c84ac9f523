"""One lidar's two range images of a frame, ray cast from a scene.

Each pixel's ray is cast against the ground and the objects' surfaces; the first hit is
return 1, and behind a porous object the next hit may be return 2. Channels are range
(with noise), intensity, elongation and the NLZ flag. The TOP lidar sweeps while the ego
moves: each column is captured at its own time and its pose is the range image pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.synth.lidar import LidarSpec, in_field_of_view, pixel_directions
from conquer.synth.motion import FRAME_INTERVAL_S, ego_pose, pose_matrix
from conquer.synth.presets import SynthPreset
from conquer.synth.raycast import NO_HIT, Hits, first_two_hits
from conquer.synth.scene import Scene
from conquer.synth.surfaces import place_surfaces
from conquer.wod import protos
from conquer.wod.geometry import rotation_rpy

#: Intensity of a ground hit (objects have their own).
_GROUND_INTENSITY = 0.08


@dataclass
class RenderedLidar:
    """One lidar's two range images [H, W, 4] and, for TOP, the pixel pose [H, W, 6]."""

    returns: tuple[np.ndarray, np.ndarray]
    pixel_pose: np.ndarray | None
    hit_points: list[np.ndarray]  # per return, [N, 3] exact hit points (frame vehicle coords)
    hit_owner: list[np.ndarray]  # per return, [N] index of the object hit, -1 for the ground


def _pixel_pose(poses: np.ndarray, h: int, origin: tuple[float, float, float]) -> np.ndarray:
    """Per-column ego poses (x, y, yaw) [W, 3] in the scene -> pixel pose [H, W, 6] float32
    (roll, pitch, yaw, x, y, z of the ego in the world; the scene's origin lies at ``origin``)."""
    pixel_pose = np.zeros((h, len(poses), 6), dtype=np.float32)
    pixel_pose[..., 2] = poses[None, :, 2]
    pixel_pose[..., 3] = poses[None, :, 0] + origin[0]
    pixel_pose[..., 4] = poses[None, :, 1] + origin[1]
    pixel_pose[..., 5] = origin[2]  # the ego drives on the scene's ground plane z = 0
    return pixel_pose


def _rolling_shutter(
    scene: Scene, frame_time: float, o_vehicle: np.ndarray, d_vehicle: np.ndarray, origin: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TOP rays at their column's capture time, in the frame's vehicle coordinates.

    ``o_vehicle``, ``d_vehicle`` [H, W, 3] are the rays in the vehicle frame at capture
    time -> (origins [H, W, 3], directions [H, W, 3], pixel pose [H, W, 6] float32 as
    roll, pitch, yaw, x, y, z of the ego in the world, the scene's origin at ``origin``).
    """
    h, w = o_vehicle.shape[:2]
    # The sweep is centred on the frame time; each column is captured at its own time.
    col_t = frame_time + (np.arange(w) / w - 0.5) * FRAME_INTERVAL_S
    poses = ego_pose(scene, col_t)  # [W, 3]
    world_to_frame = np.linalg.inv(pose_matrix(ego_pose(scene, np.array([frame_time]))[0]))
    # Rays at pixel time, expressed in the frame's vehicle coordinates; the float32 pose in
    # the scene's frame (what the reader gets at world origin 0) moves them, so reading them
    # back gives the same points there. Far from the origin the pose written is float32 of
    # the world pose, as real WOD stores it: between 32768 and 65536 m float32 steps are
    # 3.9 mm, so x and y each round by up to 2 mm and the TOP points read back move by up to
    # 2.8 mm off the ray-cast ones (2.2 mm at the wod preset's origin, y < 32768 m) -- real WOD
    # points carry that same rounding. The ray cast itself does not depend on where the scene
    # lies, so a seed gives the same points and labels at any origin.
    pixel_pose = _pixel_pose(poses, h, (0.0, 0.0, 0.0))
    pp = pixel_pose.astype(np.float64)
    rot = rotation_rpy(pp[..., 0], pp[..., 1], pp[..., 2])  # [H, W, 3, 3]
    o_world = np.einsum("hwij,hwj->hwi", rot, o_vehicle) + pp[..., 3:6]
    d_world = np.einsum("hwij,hwj->hwi", rot, d_vehicle)
    o_frame = o_world @ world_to_frame[:3, :3].T + world_to_frame[:3, 3]
    d_frame = d_world @ world_to_frame[:3, :3].T
    return o_frame, d_frame, _pixel_pose(poses, h, origin)


def _valid_returns(
    lidar: LidarSpec,
    scene: Scene,
    hits: Hits,
    visible: np.ndarray,
    preset: SynthPreset,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which rays give a first and a second return ([N] bool each), and the first hit's
    code [N] with rays that give none set to NO_HIT.

    A first return needs the hit within the field of view (``visible`` [N]) and range; a
    second one a porous first hit, a draw under ``second_return_prob`` and a hit within range.
    """
    n = len(hits.first)
    ok1 = visible & np.isfinite(hits.first) & (hits.first <= lidar.max_range)
    first_idx = np.where(ok1, hits.first_idx, NO_HIT)
    porous_first = np.zeros(n, dtype=bool)
    objs = first_idx >= 0
    porous_first[objs] = scene.porous[first_idx[objs]]
    # All N rays draw, not only those with a porous first hit: the draw order is part of the output.
    ok2 = ok1 & porous_first & (rng.random(n) < preset.second_return_prob) & np.isfinite(hits.second)
    ok2 &= hits.second <= lidar.max_range
    return first_idx, ok1, ok2


def _in_nlz(scene: Scene, pts_frame: np.ndarray, frame_time: float) -> np.ndarray:
    """Whether points [N, 3] (frame vehicle coordinates) are in the scene's NLZ -> [N] bool."""
    pose = pose_matrix(ego_pose(scene, np.array([frame_time]))[0])
    world = pts_frame @ pose[:3, :3].T + pose[:3, 3]
    lo, hi = scene.nlz.min(axis=0), scene.nlz.max(axis=0)
    return np.all((world[:, :2] >= lo) & (world[:, :2] <= hi), axis=1)


def _range_image(
    ret: int,
    hit: tuple[np.ndarray, np.ndarray, np.ndarray],
    rays: tuple[np.ndarray, np.ndarray],
    scene: Scene,
    frame_time: float,
    preset: SynthPreset,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``ret``'s range image [N, 4] float32 and its hit points [K, 3].

    ``hit`` is (range [N], hit code [N], returned [N] bool) and ``rays`` (origins,
    directions) [N, 3]. The points are where the noisy float32 range puts them along the
    ray, so reading the image back gives them exactly.
    """
    t, sid, ok = hit
    origins, dirs = rays
    n_ok = int(ok.sum())
    img = np.zeros((len(t), 4), dtype=np.float32)
    img[:, 3] = -1.0  # NLZ flag: -1 outside any no-label zone
    img[ok, 0] = t[ok] + rng.normal(0.0, preset.range_noise, size=n_ok)
    base = np.where(sid[ok] >= 0, scene.intensity[np.maximum(sid[ok], 0)], _GROUND_INTENSITY)
    img[ok, 1] = np.clip(base * (0.6 if ret else 1.0) + rng.normal(0.0, 0.02, n_ok), 0.0, None)
    img[ok, 2] = np.clip(rng.normal(0.05, 0.03, n_ok) + 0.2 * ret, 0.0, 1.5)
    r32 = img[ok, 0].astype(np.float64)
    pts = origins[ok] + dirs[ok] * r32[:, None]
    if scene.nlz is not None:
        img[ok, 3] = np.where(_in_nlz(scene, pts, frame_time), 1.0, -1.0)
    return img, pts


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
    half = scene.surfaces.dims / 2.0
    h, w = lidar.rows, lidar.cols
    d_local = pixel_directions(lidar)
    d_vehicle = d_local @ lidar.extrinsic[:3, :3].T
    o_vehicle = np.broadcast_to(lidar.extrinsic[:3, 3], (h, w, 3))
    pixel_pose = None
    if lidar.name == protos.TOP:
        o_vehicle, d_vehicle, pixel_pose = _rolling_shutter(
            scene, frame_time, o_vehicle, d_vehicle, preset.world_origin
        )
    rays = (o_vehicle.reshape(-1, 3), d_vehicle.reshape(-1, 3))
    hits = first_two_hits(lidar, *rays, (center, half, heading), scene.surfaces.owner)
    first_idx, ok1, ok2 = _valid_returns(lidar, scene, hits, in_field_of_view(lidar, d_local), preset, rng)

    images, points, owners = [], [], []
    for ret, hit in enumerate(((hits.first, first_idx, ok1), (hits.second, hits.second_idx, ok2))):
        img, pts = _range_image(ret, hit, rays, scene, frame_time, preset, rng)
        images.append(img.reshape(h, w, 4))
        points.append(pts)
        owners.append(hit[1][hit[2]])
    return RenderedLidar((images[0], images[1]), pixel_pose, points, owners)
