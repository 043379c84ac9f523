"""Where the ego and the objects are at a time: the ego drives straight, objects move at
constant velocity."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.synth.scene import Scene
from conquer.wod.geometry import rotation_rpy, transform_matrix

#: Frames are 10 Hz, and the TOP sweep takes one frame interval.
FRAME_INTERVAL_S = 0.1


def ego_pose(scene: Scene, t: np.ndarray) -> np.ndarray:
    """Ego (x, y, yaw) in the world at times ``t`` [K] -> [K, 3]; straight at constant speed."""
    t = np.asarray(t, dtype=np.float64)
    yaw = np.full_like(t, scene.ego_start[2])
    x = scene.ego_start[0] + scene.ego_speed * t * np.cos(yaw)
    y = scene.ego_start[1] + scene.ego_speed * t * np.sin(yaw)
    return np.stack([x, y, yaw], axis=-1)


def pose_matrix(xyyaw: np.ndarray) -> np.ndarray:
    """Vehicle -> world [4, 4] of an ego pose (x, y, yaw) [3] on the ground plane."""
    return transform_matrix(rotation_rpy(0.0, 0.0, xyyaw[2]), np.array([xyyaw[0], xyyaw[1], 0.0]))


@dataclass
class FrameState:
    """The ego pose and the objects at one frame time, objects in the frame's vehicle coordinates."""

    pose: np.ndarray  # [4, 4] vehicle -> world
    world_to_frame: np.ndarray  # [4, 4] world -> vehicle
    center: np.ndarray  # [M, 3] object hit-box centres
    heading: np.ndarray  # [M] object headings, wrapped to [-pi, pi]


def frame_state(scene: Scene, t: float) -> FrameState:
    """The ego and the objects of ``scene`` at time ``t`` (s)."""
    pose_xyyaw = ego_pose(scene, np.array([t]))[0]
    pose = pose_matrix(pose_xyyaw)
    world_to_frame = np.linalg.inv(pose)
    center_w = scene.center.copy()
    center_w[:, :2] += scene.velocity * t
    center = center_w @ world_to_frame[:3, :3].T + world_to_frame[:3, 3]
    heading = np.angle(np.exp(1j * (scene.heading - pose_xyyaw[2])))
    return FrameState(pose=pose, world_to_frame=world_to_frame, center=center, heading=heading)
