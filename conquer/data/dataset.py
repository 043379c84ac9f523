"""Training / evaluation samples from the parquet cache, and their collation into sparse batches.

A sample is one cached frame: its voxels (coordinates + mean features, from the cache,
capped at ``max_voxels`` by a random subset) and its targets (boxes of the detected
classes inside the point range with at least one point, their model class indices and
box codes). Augmentation re-voxelizes points; without it the cached voxels are used as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset

from conquer.classes import type_to_index
from conquer.config import AugmentConfig, VoxelConfig
from conquer.data.cache import CacheSplit
from conquer.frame_id import frame_rng
from conquer.ops.box_coder import BoxCoder


class SampleKey(NamedTuple):
    """What a training sampler asks the dataset for: a frame, where in the run (augmentation is
    seeded by frame and epoch) and whether GT-Aug pastes there (the run's fade)."""

    index: int
    epoch: int = 0
    step: int = 0
    gt_aug: bool = True


@dataclass
class Sample:
    frame_id: str
    voxel_coords: np.ndarray  # [V, 3] int32 (z, y, x)
    voxel_features: np.ndarray  # [V, 5] float32
    boxes: np.ndarray  # [M, 7] float32
    labels: np.ndarray  # [M] int64 model class index


def select_targets(boxes: np.ndarray, types: np.ndarray, num_points: np.ndarray, cfg: VoxelConfig) -> np.ndarray:
    """Mask of GTs used for training: detected classes, centre in the BEV range, >= 1 point."""
    r = cfg.point_cloud_range
    inside = (boxes[:, 0] >= r[0]) & (boxes[:, 0] < r[3]) & (boxes[:, 1] >= r[1]) & (boxes[:, 1] < r[4])
    return (type_to_index(types) >= 0) & inside & (num_points > 0)


class CacheDataset(Dataset):
    """Frames of a prepared split as :class:`Sample` s (voxels straight from the cache)."""

    def __init__(self, split_dir: str | Path, voxel: VoxelConfig, max_voxels: int, shuffle_voxels: bool = False,
                 seed: int = 0, augment: AugmentConfig | None = None, cap_rule: str = "random"):
        self.split_dir = Path(split_dir)
        self.voxel = voxel
        self.max_voxels = max_voxels
        self.cap_rule = cap_rule  # model.voxel_cap_rule
        self.shuffle_voxels = shuffle_voxels
        self.seed = seed
        self.augment = augment if augment is not None and augment.enabled else None
        self.cache: CacheSplit | None = None
        self._ids = CacheSplit(self.split_dir, expect=voxel).frame_ids
        self.augmentor = None
        if self.augment is not None:
            from conquer.data.augmentor import build_augmentor
            from conquer.data.gt_database import require_gt_database

            self.augmentor = build_augmentor(self.augment, self.split_dir, seed)
            if self.augmentor.gt_aug is not None:
                require_gt_database(self.split_dir, self.augment.gt_aug_classes)

    def __len__(self) -> int:
        return len(self._ids)

    def _split(self) -> CacheSplit:
        # Opened lazily so that each loader worker has its own file handles.
        if self.cache is None:
            self.cache = CacheSplit(self.split_dir, expect=self.voxel)
        return self.cache

    def __getitem__(self, key: int | SampleKey) -> Sample:
        # Training samplers pass a SampleKey: augmentation is seeded by frame and epoch; whether
        # GT-Aug pastes is the run's (its fade), on for a plain frame index.
        index, epoch, _, gt_aug = SampleKey(*key) if isinstance(key, tuple) else SampleKey(key)
        split = self._split()
        augmented = self.augment is not None and split.has_labels
        # Augmentation re-voxelizes the points; otherwise the cached voxels are used: read one of the two.
        frame = split.read_frame(index, points=augmented, voxels=not augmented)
        if augmented:
            return self._augmented(frame, index, epoch, gt_aug)
        # Above the cap a random subset, in training and at eval alike: the released code
        # shuffles the points before voxelising in both (EFG config.yaml:41-58), where the
        # first voxels in grid (z-major) order would drop the highest ones. At eval it is
        # seeded by the frame id, so predictions do not depend on order, workers or seed.
        rng = np.random.default_rng((self.seed, index)) if self.shuffle_voxels else frame_rng(frame.frame_id)
        if self.cap_rule == "first_met" and len(frame.voxel_coords) > self.max_voxels:
            # The code's cap needs the points' visiting order: voxelise them again, with the
            # cache's own shuffle at eval (prepare seeds it by the frame id), a fresh one in training.
            vox = self._voxelize(split.read_frame(index, points=True, voxels=False).points, rng)
            coords, feats = vox.coords, vox.features
        else:
            coords, feats = self._cap_voxels(frame.voxel_coords, frame.voxel_features, rng)
        if frame.labels is None:
            boxes, labels = np.zeros((0, 7), np.float32), np.zeros(0, np.int64)
        else:
            lab = frame.labels
            keep = select_targets(lab["boxes"], lab["label"], lab["num_points"], self.voxel)
            boxes, labels = lab["boxes"][keep].astype(np.float32), type_to_index(lab["label"][keep])
        return Sample(frame.frame_id, coords, feats, boxes, labels)

    def _voxelize(self, points: np.ndarray, rng: np.random.Generator):
        """``points`` voxelised and capped at ``max_voxels`` by ``cap_rule``."""
        from conquer.data.voxelize import voxelize, voxelize_first_met

        if self.cap_rule == "first_met":
            return voxelize_first_met(points, self.voxel, rng, self.max_voxels)
        vox = voxelize(points, self.voxel, rng)
        vox.coords, vox.features = self._cap_voxels(vox.coords, vox.features, rng)
        return vox

    def _cap_voxels(self, coords: np.ndarray, feats: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """At most ``max_voxels`` voxels: a uniform random subset drawn with ``rng``, kept in grid order."""
        if len(coords) <= self.max_voxels:
            return coords, feats
        keep = np.sort(rng.choice(len(coords), self.max_voxels, replace=False))
        return coords[keep], feats[keep]

    def _augmented(self, frame, index: int, epoch: int, gt_aug: bool = True) -> Sample:
        from conquer.data.augmentor import Scene

        rng = np.random.default_rng((self.seed, epoch, index))
        lab = frame.labels
        scene = Scene(frame.points, lab["boxes"].astype(np.float32), lab["label"].astype(np.int64),
                      lab["num_points"].astype(np.int64))
        scene = self.augmentor(scene, frame.frame_id, rng, gt_aug)
        vox = self._voxelize(scene.points, rng)
        keep = select_targets(scene.boxes, scene.types, scene.num_points, self.voxel)
        return Sample(frame.frame_id, vox.coords, vox.features, scene.boxes[keep].astype(np.float32),
                      type_to_index(scene.types[keep]))


def collate(samples: list[Sample], coder: BoxCoder) -> dict:
    """Samples -> a batch: ``voxel_coords`` [V, 4] int32 (batch, z, y, x), ``voxel_features``
    [V, 5], ``targets`` (per sample: ``labels``, ``boxes``, ``codes``), ``frame_ids``."""
    coords = [np.concatenate([np.full((len(s.voxel_coords), 1), b, np.int32), s.voxel_coords], 1)
              for b, s in enumerate(samples)]
    targets = []
    for s in samples:
        boxes = torch.from_numpy(s.boxes).double()
        targets.append({"labels": torch.from_numpy(s.labels), "boxes": boxes, "codes": coder.encode(boxes)})
    return {
        "voxel_coords": torch.from_numpy(np.concatenate(coords) if coords else np.zeros((0, 4), np.int32)),
        "voxel_features": torch.from_numpy(np.concatenate([s.voxel_features for s in samples])),
        "batch_size": len(samples),
        "targets": targets,
        "frame_ids": [s.frame_id for s in samples],
    }
