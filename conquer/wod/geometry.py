"""Small rigid-transform helpers shared by the WOD reader and the synthetic writer (:mod:`conquer.synth`)."""

from __future__ import annotations

import numpy as np


def rotation_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` ([..., 3, 3]), WOD's convention."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    out = np.empty(np.shape(roll) + (3, 3), dtype=np.float64)
    out[..., 0, 0] = cy * cp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 0] = sy * cp
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 0] = -sp
    out[..., 2, 1] = cp * sr
    out[..., 2, 2] = cp * cr
    return out


def rotate_rpy(v: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``rotation_rpy(roll, pitch, yaw) @ v`` per row of ``v`` [N, 3], without building matrices."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    cr, sr = np.cos(roll), np.sin(roll)
    y, z = cr * y - sr * z, sr * y + cr * z  # Rx(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    x, z = cp * x + sp * z, cp * z - sp * x  # Ry(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    x, y = cy * x - sy * y, sy * x + cy * y  # Rz(yaw)
    return np.stack([x, y, z], axis=1)


def transform_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous matrix from a 3x3 rotation and a translation."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out
