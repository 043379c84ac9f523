"""Training augmentation (as CenterPoint / the released code): GT-Aug, global flip, rotation, scaling.

Every function takes and returns ``points`` [N, 5] (x, y, z, intensity, elongation) and
``boxes`` [M, 7] (x, y, z, length, width, height, heading) and keeps them consistent:
the points inside each box before a global transform are exactly the points inside it
after (``tests/data/test_augment.py``). Randomness comes from the ``numpy`` generator
passed in, seeded per (seed, epoch, frame) by the dataset, so loader workers and resumed
runs draw the same augmentation.

GT-Aug pastes objects of other frames from the GT database at their original positions
(the released code's ``gt_sampling``): per class a fixed number of candidates, dropped if
their BEV footprint touches an existing box or an earlier candidate. The scene's points
inside a pasted box are kept (the released code) or removed before its points are added
(``gt_aug_remove_points``, OpenPCDet).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from conquer.classes import CLASS_NAMES, CLASS_TYPES
from conquer.config import AugmentConfig
from conquer.data.gt_database import read_gt_database
from conquer.ops.boxes import points_in_boxes_mask
from conquer.ops.iou3d import iou_matrix
from conquer.ops.nms import rotated_nms


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def flip(points: np.ndarray, boxes: np.ndarray, axis: str) -> tuple[np.ndarray, np.ndarray]:
    """Mirror across the x axis (``"x"``: y -> -y) or the y axis (``"y"``: x -> -x)."""
    points, boxes = points.copy(), boxes.copy()
    if axis == "x":
        points[:, 1] *= -1
        boxes[:, 1] *= -1
        boxes[:, 6] = -boxes[:, 6]
    elif axis == "y":
        points[:, 0] *= -1
        boxes[:, 0] *= -1
        boxes[:, 6] = np.pi - boxes[:, 6]
    else:
        raise ValueError(f"flip axis must be 'x' or 'y', got {axis!r}")
    boxes[:, 6] = _wrap(boxes[:, 6])
    return points, boxes


def rotate(points: np.ndarray, boxes: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the scene about the z axis by ``angle`` (radians, counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]], dtype=np.float64)
    points, boxes = points.copy(), boxes.copy()
    points[:, :2] = (points[:, :2].astype(np.float64) @ rot.T).astype(points.dtype)
    boxes[:, :2] = (boxes[:, :2].astype(np.float64) @ rot.T).astype(boxes.dtype)
    boxes[:, 6] = _wrap(boxes[:, 6] + angle)
    return points, boxes


def scale(points: np.ndarray, boxes: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Scale the scene (positions and box sizes) by ``factor`` about the origin."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] *= factor
    boxes[:, :6] *= factor
    return points, boxes


def global_augment(points: np.ndarray, boxes: np.ndarray, cfg: AugmentConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Flip (each configured axis with ``flip_prob``), then rotate, then scale."""
    for axis in cfg.flip_axes:
        if rng.random() < cfg.flip_prob:
            points, boxes = flip(points, boxes, axis)
    lo, hi = cfg.rotation_range
    if hi > lo:
        points, boxes = rotate(points, boxes, float(rng.uniform(lo, hi)))
    lo, hi = cfg.scale_range
    if hi > lo:
        points, boxes = scale(points, boxes, float(rng.uniform(lo, hi)))
    return points, boxes


@dataclass
class _ClassBank:
    boxes: np.ndarray  # [K, 7]
    frame_ids: np.ndarray  # [K] object
    offsets: np.ndarray  # [K + 1] into points
    points: np.ndarray  # [P, 5], xyz relative to the box centre


class GTSampler:
    """GT-Aug from a train split's GT database (loaded once, lazily, per process)."""

    def __init__(self, split_dir: str | Path, cfg: AugmentConfig):
        self.split_dir = Path(split_dir)
        self.cfg = cfg
        self._banks: dict[int, _ClassBank] | None = None

    def _load(self) -> dict[int, _ClassBank]:
        if self._banks is None:
            table = read_gt_database(self.split_dir, [c for c, n in zip(CLASS_NAMES, self.cfg.gt_aug_samples) if n])
            table = table.filter(pa.compute.greater_equal(table.column("num_points"), self.cfg.gt_aug_min_points))
            banks = {}
            labels = table.column("label").to_numpy()
            for code in CLASS_TYPES:
                sub = table.filter(pa.array(labels == code))
                pts = sub.column("points").combine_chunks()
                offsets = pts.offsets.to_numpy() if len(sub) else np.zeros(1, np.int32)
                flat = (pts.values.values.to_numpy(zero_copy_only=False).reshape(-1, 5) if len(sub)
                        else np.zeros((0, 5), np.float32))
                boxes = (sub.column("box").combine_chunks().values.to_numpy().reshape(-1, 7) if len(sub)
                         else np.zeros((0, 7), np.float32))
                banks[code] = _ClassBank(boxes, np.asarray(sub.column("frame_id").to_pylist(), dtype=object),
                                         offsets - offsets[0], flat)
            self._banks = banks
        return self._banks

    def sample(self, frame_id: str, points: np.ndarray, boxes: np.ndarray, types: np.ndarray,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Paste sampled objects: (points, boxes, types, num_points of the pasted ones) where the
        returned boxes / types are the existing ones followed by the pasted ones."""
        banks = self._load()
        cand_boxes, cand_types, cand_idx = [], [], []
        for code, count in zip(CLASS_TYPES, self.cfg.gt_aug_samples):
            if self.cfg.gt_aug_count == "fill":
                # The code (EFG efg/data/db_sampler.py:114-118): up to N objects of the class in
                # the scene, so a crowded frame gets fewer pasted ones.
                count = max(0, count - int((types == code).sum()))
            bank = banks.get(code)
            if not count or bank is None or len(bank.boxes) == 0:
                continue
            # Objects of the frame itself are already in the scene.
            pool = np.flatnonzero(bank.frame_ids != frame_id)
            if len(pool) == 0:
                continue
            pick = rng.choice(pool, size=min(count, len(pool)), replace=False)
            cand_boxes.append(bank.boxes[pick])
            cand_types.append(np.full(len(pick), code, np.int64))
            cand_idx.append(np.stack([np.full(len(pick), code), pick], 1))
        if not cand_boxes:
            return points, boxes, types, np.zeros(0, np.int64)
        cb = np.concatenate(cand_boxes).astype(np.float32)
        ct = np.concatenate(cand_types)
        ci = np.concatenate(cand_idx)
        # Not touching any existing box ...
        free = ~(iou_matrix(cb, boxes, mode="bev") > 0).any(axis=1) if len(boxes) else np.ones(len(cb), bool)
        cb, ct, ci = cb[free], ct[free], ci[free]
        if len(cb) == 0:
            return points, boxes, types, np.zeros(0, np.int64)
        # ... nor an earlier candidate (greedy in random order = NMS at IoU 0 on random scores).
        keep = rotated_nms(torch.from_numpy(cb.astype(np.float64)), torch.from_numpy(rng.random(len(cb))),
                           torch.zeros(len(cb), dtype=torch.int64), iou_threshold=0.0).numpy()
        cb, ct, ci = cb[keep], ct[keep], ci[keep]
        pasted, diffs = [], []
        for code in np.unique(ci[:, 0]):
            bank = banks[int(code)]
            rows = ci[ci[:, 0] == code, 1]
            starts, ends = bank.offsets[rows], bank.offsets[rows + 1]
            lens = ends - starts
            idx = np.repeat(starts - np.r_[0, np.cumsum(lens)[:-1]], lens) + np.arange(lens.sum())
            obj_pts = bank.points[idx].copy()
            obj_pts[:, :3] += np.repeat(bank.boxes[rows, :3], lens, axis=0)
            pasted.append(obj_pts)
            diffs.append(lens)
        # Candidates were grouped by class code in CLASS_TYPES order, so ``cb`` / ``ct`` are
        # already in the order of the per-class loop above.
        if self.cfg.gt_aug_remove_points and len(points):
            points = points[~points_in_boxes_mask(points[:, :3], cb).any(axis=1)]
        new_points = np.concatenate([points, *pasted]).astype(points.dtype)
        return (new_points, np.concatenate([boxes, cb]).astype(boxes.dtype), np.concatenate([types, ct]),
                np.concatenate(diffs).astype(np.int64))
