"""One frame of a synthetic scene as a serialized WOD v1 ``Frame`` proto.

The frame holds the context (five laser calibrations, the segment's stats), the ego
pose, zlib-compressed range images for both returns of every lidar (range, intensity,
elongation, NLZ flag), the TOP range image pose, camera projections (zeros: there are no
cameras), the no-label zone and laser labels with exact ``num_lidar_points_in_box`` and
difficulty levels.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from conquer.ops.boxes import count_points_in_boxes
from conquer.synth.lidar import LidarSpec
from conquer.synth.motion import FRAME_INTERVAL_S, FrameState, frame_state
from conquer.synth.presets import SynthPreset
from conquer.synth.range_images import RenderedLidar, render_lidar
from conquer.synth.scene import Scene
from conquer.synth.surfaces import CLUTTER
from conquer.wod import protos

#: Label boxes are the hit geometry enlarged by this much per side, so every point that
#: hits an object is inside its label box and ground points never are.
LABEL_MARGIN = 0.05


def _matrix_float_bytes(array: np.ndarray) -> bytes:
    """``array`` as a zlib-compressed ``MatrixFloat`` (float32, its shape)."""
    m = protos.MatrixFloat()
    m.data.extend(array.reshape(-1).astype(np.float32).tolist())
    m.shape.dims.extend(array.shape)
    return zlib.compress(m.SerializeToString(), 6)


def _camera_projection_bytes(h: int, w: int) -> bytes:
    """An all-zero [h, w, 6] camera projection, zlib-compressed (no pixel sees a camera)."""
    m = protos.MatrixInt32()
    m.data.extend([0] * (h * w * 6))
    m.shape.dims.extend([h, w, 6])
    return zlib.compress(m.SerializeToString(), 6)


def _add_calibration(frame: protos.Frame, lidar: LidarSpec) -> None:
    """The lidar's context calibration: beam inclinations and extrinsic."""
    calib = frame.context.laser_calibrations.add()
    calib.name = lidar.name
    if lidar.beam_inclinations is not None:
        calib.beam_inclinations.extend(lidar.beam_inclinations.tolist())
    calib.beam_inclination_min = lidar.inclination_min
    calib.beam_inclination_max = lidar.inclination_max
    calib.extrinsic.transform.extend(lidar.extrinsic.reshape(-1).tolist())


def _add_laser(frame: protos.Frame, lidar: LidarSpec, rendered: RenderedLidar) -> None:
    """The lidar's two compressed range images, camera projections and TOP pixel pose."""
    laser = frame.lasers.add()
    laser.name = lidar.name
    cam = _camera_projection_bytes(lidar.rows, lidar.cols)
    for ri, image in zip((laser.ri_return1, laser.ri_return2), rendered.returns):
        ri.range_image_compressed = _matrix_float_bytes(image)
        ri.camera_projection_compressed = cam
    if rendered.pixel_pose is not None:
        laser.ri_return1.range_image_pose_compressed = _matrix_float_bytes(rendered.pixel_pose)


def _add_nlz(frame: protos.Frame, scene: Scene, segment: str, origin: tuple[float, float, float]) -> None:
    """The scene's no-label zone polygon (world coordinates, the scene's origin at ``origin``)."""
    zone = frame.no_label_zones.add()
    zone.x.extend((scene.nlz[:, 0] + origin[0]).tolist())
    zone.y.extend((scene.nlz[:, 1] + origin[1]).tolist())
    zone.id = f"{segment[:8]}_nlz"


@dataclass
class _Labels:
    """The laser labels of a frame (arrays over the L labelled objects)."""

    objects: np.ndarray  # [L] index of each labelled object in the scene
    boxes: np.ndarray  # [L, 7] x, y, z, length, width, height, heading (frame vehicle coords)
    velocity: np.ndarray  # [L, 3] frame vehicle coords
    counts: np.ndarray  # [L] hit points in each box
    difficulty: np.ndarray  # [L] detection (and tracking) difficulty level


def _labels(scene: Scene, state: FrameState, hits: np.ndarray, rng: np.random.Generator) -> _Labels:
    """Every Vehicle / Pedestrian / Cyclist / Sign, with exact point counts of ``hits`` [N, 3].

    Objects with at most 5 points are LEVEL_2, and a random quarter of those with at most 20.
    """
    labelled = np.flatnonzero(scene.kind != CLUTTER)
    dims = scene.dims[labelled] + 2 * LABEL_MARGIN
    boxes = np.concatenate([state.center[labelled], dims, state.heading[labelled, None]], axis=1)
    counts = count_points_in_boxes(hits, boxes)
    vel_frame = np.concatenate([scene.velocity[labelled], np.zeros((len(labelled), 1))], axis=1)
    vel_frame = vel_frame @ state.world_to_frame[:3, :3].T
    difficulty = np.where(
        (counts <= 5) | ((counts <= 20) & (rng.random(len(labelled)) < 0.25)),
        protos.LEVEL_2,
        protos.DIFFICULTY_UNKNOWN,
    )
    return _Labels(objects=labelled, boxes=boxes, velocity=vel_frame, counts=counts, difficulty=difficulty)


def _add_labels(frame: protos.Frame, scene: Scene, labels: _Labels) -> None:
    """One ``laser_labels`` entry per labelled object (protos are filled one message at a time)."""
    for k, obj in enumerate(labels.objects):
        lab = frame.laser_labels.add()
        b = lab.box
        b.center_x, b.center_y, b.center_z = labels.boxes[k, :3].tolist()
        b.length, b.width, b.height, b.heading = labels.boxes[k, 3:7].tolist()
        lab.metadata.speed_x, lab.metadata.speed_y = labels.velocity[k, :2].tolist()
        lab.type = int(scene.kind[obj])
        lab.id = scene.ids[obj]
        lab.num_lidar_points_in_box = int(labels.counts[k])
        lab.detection_difficulty_level = int(labels.difficulty[k])
        lab.tracking_difficulty_level = int(labels.difficulty[k])


def _truth(scene: Scene, labels: _Labels, hits: np.ndarray, hit_owner: np.ndarray) -> dict:
    """What the frame encodes, for the round-trip tests (see :func:`render_frame`)."""
    label_row = np.full(len(scene.kind), -1)
    label_row[labels.objects] = np.arange(len(labels.objects))
    return {
        "hit_points": hits,
        "boxes": labels.boxes,
        "type": scene.kind[labels.objects],
        "num_points": labels.counts,
        # Row of ``boxes`` of the labelled object each hit point is on, -1 for the ground or clutter.
        "hit_label": np.where(hit_owner >= 0, label_row[np.maximum(hit_owner, 0)], -1),
    }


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
    round-trip tests). Truth does not depend on ``preset.world_origin``; far from the
    origin the TOP points read back differ from it by the float32 pixel pose rounding
    (up to ~2.8 mm at 5e4 m, see :mod:`conquer.synth.range_images`).
    """
    t = frame_index * FRAME_INTERVAL_S
    state = frame_state(scene, t)
    frame = protos.Frame()
    frame.context.name = segment
    frame.timestamp_micros = start_micros + int(round(t * 1e6))
    # Only what is written in world coordinates moves with the preset's world origin (the
    # pose, the TOP pixel pose, the NLZ); labels and points are in the vehicle frame.
    world_pose = state.pose.copy()
    world_pose[:3, 3] += preset.world_origin
    frame.pose.transform.extend(world_pose.reshape(-1).tolist())
    if stats is not None:
        frame.context.stats.CopyFrom(stats)
    # Truth in the reader's order: by return, then lidar name.
    hits_by_return: list[list[np.ndarray]] = [[], []]
    owner_by_return: list[list[np.ndarray]] = [[], []]
    for lidar in sorted(lidars, key=lambda spec: spec.name):
        _add_calibration(frame, lidar)
        rendered = render_lidar(lidar, scene, (state.center, state.heading), t, preset, rng)
        _add_laser(frame, lidar, rendered)
        for ret in range(2):
            hits_by_return[ret].append(rendered.hit_points[ret])
            owner_by_return[ret].append(rendered.hit_owner[ret])
    if scene.nlz is not None:
        _add_nlz(frame, scene, segment, preset.world_origin)
    hits = np.concatenate(hits_by_return[0] + hits_by_return[1])
    hit_owner = np.concatenate(owner_by_return[0] + owner_by_return[1])
    labels = _labels(scene, state, hits, rng)
    _add_labels(frame, scene, labels)
    return frame.SerializeToString(), _truth(scene, labels, hits, hit_owner)
