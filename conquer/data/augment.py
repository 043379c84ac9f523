"""Training augmentation's transforms (as CenterPoint / the released code): GT-Aug, global flip,
rotation, scaling; :mod:`conquer.data.augmentor` runs them as ``train.augment.steps`` lists them.

Every function takes and returns ``points`` [N, 5] (x, y, z, intensity, elongation) and
``boxes`` [M, 7] (x, y, z, length, width, height, heading) and keeps them consistent:
the points inside each box before a global transform are exactly the points inside it
after (``tests/data/test_augment.py``). Randomness comes from the ``numpy`` generator
passed in, seeded per (seed, epoch, frame) by the dataset, so loader workers and resumed
runs draw the same augmentation.

GT-Aug pastes objects of other frames from the GT database at their original positions
(the released code's ``gt_sampling``): per class a fixed number of candidates, dropped if
their BEV footprint touches an existing box or another candidate (drawn per frame, or from the
released code's per-process queues: ``gt_aug_sampling``). The scene's points
inside a pasted box are kept (the released code) or removed before its points are added
(``gt_aug_remove_points``, OpenPCDet).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
import torch.distributed as dist
from torch.utils.data import get_worker_info

from conquer.classes import CLASS_TYPES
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


@dataclass
class _ClassBank:
    boxes: np.ndarray  # [K, 7]
    frame_ids: np.ndarray  # [K] object
    offsets: np.ndarray  # [K + 1] into points
    points: np.ndarray  # [P, 5], xyz relative to the box centre


class _Queue:
    """The released code's per-class object queue (EFG efg/data/db_sampler.py:15-61): the next
    objects of a shuffled list; the draw that reaches its end gets only what is left, then the
    list is reshuffled."""

    def __init__(self, order: np.ndarray, rng: np.random.Generator):
        self.order, self.rng, self.pos = order, rng, 0

    def take(self, num: int) -> np.ndarray:
        if self.pos + num >= len(self.order):
            out = self.order[self.pos:]
            self.order, self.pos = self.rng.permutation(self.order), 0
            return out
        self.pos += num
        return self.order[self.pos - num:self.pos]


#: No candidates: (boxes [0, 7], types [0], (class, bank row) [0, 2]).
_NONE = (np.zeros((0, 7), np.float32), np.zeros(0, np.int64), np.zeros((0, 2), np.int64))


class GTSampler:
    """GT-Aug from a train split's GT database (loaded once, lazily, per process)."""

    def __init__(self, split_dir: str | Path, cfg: AugmentConfig, seed: int = 0):
        self.split_dir = Path(split_dir)
        self.cfg = cfg
        self.seed = seed  # the queues' ("queue" sampling)
        self._banks: dict[int, _ClassBank] | None = None
        self._queues: dict[int, _Queue] = {}

    def _load(self) -> dict[int, _ClassBank]:
        if self._banks is None:
            table = read_gt_database(self.split_dir, self.cfg.gt_aug_classes, self.cfg.gt_aug_min_points)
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

    def _requests(self, types: np.ndarray, banks: dict[int, _ClassBank]) -> Iterator[tuple[int, int, _ClassBank]]:
        """Per class with objects to draw and a bank to draw them from: (class code, count, bank).
        The count is N, or with "fill" (the code, EFG efg/data/db_sampler.py:114-118) N minus the
        class's objects in the scene, so a crowded frame gets fewer pasted ones."""
        for code, count in zip(CLASS_TYPES, self.cfg.gt_aug_samples):
            if self.cfg.gt_aug_count == "fill":
                count = max(0, count - int((types == code).sum()))
            bank = banks.get(code)
            if count and bank is not None and len(bank.boxes):
                yield code, count, bank

    def _drawn_candidates(self, frame_id: str, boxes: np.ndarray, types: np.ndarray, banks: dict[int, _ClassBank],
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ours: per class a draw without replacement with ``rng`` (the frame's own objects
        excluded); candidates touching a box of the scene dropped, then those touching each other
        greedily in random order. (boxes [K, 7], types [K], (class, bank row) [K, 2])."""
        cand_boxes, cand_types, cand_idx = [], [], []
        for code, count, bank in self._requests(types, banks):
            # Objects of the frame itself are already in the scene.
            pool = np.flatnonzero(bank.frame_ids != frame_id)
            if len(pool) == 0:
                continue
            pick = rng.choice(pool, size=min(count, len(pool)), replace=False)
            cand_boxes.append(bank.boxes[pick])
            cand_types.append(np.full(len(pick), code, np.int64))
            cand_idx.append(np.stack([np.full(len(pick), code), pick], 1))
        if not cand_boxes:
            return _NONE
        cb = np.concatenate(cand_boxes).astype(np.float32)
        ct = np.concatenate(cand_types)
        ci = np.concatenate(cand_idx)
        # Not touching any existing box ...
        free = ~(iou_matrix(cb, boxes, mode="bev") > 0).any(axis=1) if len(boxes) else np.ones(len(cb), bool)
        cb, ct, ci = cb[free], ct[free], ci[free]
        if len(cb) == 0:
            return _NONE
        # ... nor an earlier candidate (greedy in random order = NMS at IoU 0 on random scores).
        keep = rotated_nms(torch.from_numpy(cb.astype(np.float64)), torch.from_numpy(rng.random(len(cb))),
                           torch.zeros(len(cb), dtype=torch.int64), iou_threshold=0.0).numpy()
        return cb[keep], ct[keep], ci[keep]

    def _queue_candidates(self, boxes: np.ndarray, types: np.ndarray,
                          banks: dict[int, _ClassBank]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The released code's draw (EFG efg/data/db_sampler.py:15-61, 176-204): per class the next
        objects of this process's shuffled queue, class after class; a candidate touching a box of
        the scene, an accepted one or a later candidate is dropped (of two touching candidates
        the later is kept). (boxes [K, 7], types [K], (class, bank row) [K, 2])."""
        placed = boxes.astype(np.float32)
        out_b, out_t, out_i = [], [], []
        for code, count, bank in self._requests(types, banks):
            rows = self._queue(code, len(bank.boxes)).take(count)
            cand = bank.boxes[rows].astype(np.float32)
            both = np.concatenate([placed, cand])
            touch = iou_matrix(both, both, mode="bev") > 0
            np.fill_diagonal(touch, False)
            active = np.ones(len(both), bool)
            # Written as the code's loop: whether a candidate stays depends on the ones dropped
            # before it (at most N candidates a class).
            for i in range(len(placed), len(both)):
                active[i] = not (touch[i] & active).any()
            keep = active[len(placed):]
            placed = np.concatenate([placed, cand[keep]])
            out_b.append(cand[keep])
            out_t.append(np.full(int(keep.sum()), code, np.int64))
            out_i.append(np.stack([np.full(int(keep.sum()), code), rows[keep]], 1))
        if not out_b:
            return _NONE
        return np.concatenate(out_b), np.concatenate(out_t), np.concatenate(out_i)

    def _queue(self, code: int, n: int) -> _Queue:
        """This process's queue of class ``code``: the code's BatchSampler gives each rank a slice of
        one shuffled list; each loader worker holds its own copy and reshuffles it on its own."""
        if code not in self._queues:
            rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
            info = get_worker_info()
            per_rank = -(-n // world)
            order = np.random.default_rng((self.seed, code)).permutation(n)
            order = np.resize(order, per_rank * world)[rank * per_rank:(rank + 1) * per_rank]
            worker = 0 if info is None else info.id
            self._queues[code] = _Queue(order, np.random.default_rng((self.seed, code, rank, worker)))
        return self._queues[code]

    def sample(self, frame_id: str, points: np.ndarray, boxes: np.ndarray, types: np.ndarray,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Paste sampled objects: (points, boxes, types, num_points of the pasted ones) where the
        returned boxes / types are the existing ones followed by the pasted ones."""
        banks = self._load()
        if self.cfg.gt_aug_sampling == "queue":
            cb, ct, ci = self._queue_candidates(boxes, types, banks)
        else:
            cb, ct, ci = self._drawn_candidates(frame_id, boxes, types, banks, rng)
        if len(cb) == 0:
            return points, boxes, types, np.zeros(0, np.int64)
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
