"""Augmentation keeps points and boxes consistent; GT-Aug pastes without collisions; fade follows the epoch."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from conquer.config import AugmentConfig
from conquer.data.augment import GTSampler, flip, rotate, scale
from conquer.data.augmentor import Scene, build_augmentor
from conquer.data.cache import CacheSplit
from conquer.data.dataset import CacheDataset
from conquer.ops.boxes import points_in_boxes_mask
from conquer.ops.iou3d import iou_matrix
from conquer.train.run_span import RunSpan
from conquer.train.sampler import EpochBatchSampler

REPO = Path(__file__).resolve().parents[2]


def _scene(seed=0, n_boxes=6):
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.uniform(-25, 25, (n_boxes, 2)), rng.uniform(0, 1.5, (n_boxes, 1)),
                            rng.uniform(0.6, 5, (n_boxes, 3)), rng.uniform(-np.pi, np.pi, (n_boxes, 1))],
                           1).astype(np.float32)
    points = np.concatenate([rng.uniform(-30, 30, (20000, 2)), rng.uniform(-1, 3, (20000, 1)),
                             rng.random((20000, 2))], 1)
    return points.astype(np.float32), boxes


@pytest.mark.parametrize("op", ["flip_x", "flip_y", "rotate", "scale", "all"])
def test_points_in_boxes_are_preserved(op):
    points, boxes = _scene()
    before = points_in_boxes_mask(points[:, :3], boxes)
    assert before.sum() > 50
    rng = np.random.default_rng(3)
    if op == "flip_x":
        p, b = flip(points, boxes, "x")
    elif op == "flip_y":
        p, b = flip(points, boxes, "y")
    elif op == "rotate":
        p, b = rotate(points, boxes, 0.7)
    elif op == "scale":
        p, b = scale(points, boxes, 1.17)
    else:
        n = np.zeros(len(boxes), np.int64)
        cfg = AugmentConfig(flip_prob=1.0, gt_aug=False)
        scene = build_augmentor(cfg, ".", 0)(Scene(points, boxes, n, n), "f", rng)
        p, b = scene.points, scene.boxes
    after = points_in_boxes_mask(p[:, :3], b)
    # Points within float error of a face may flip membership; nothing else may.
    assert (before != after).sum() <= 2
    assert np.all(np.abs(b[:, 6]) <= np.pi + 1e-6)
    assert not np.allclose(p[:, :2], points[:, :2])


def test_flip_and_rotation_conventions():
    box = np.array([[10.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.3]], np.float32)
    pt = np.zeros((1, 5), np.float32)
    _, b = flip(pt, box, "x")
    assert np.allclose(b[0, [0, 1, 6]], [10.0, -5.0, -0.3])
    _, b = flip(pt, box, "y")
    assert np.allclose(b[0, [0, 1, 6]], [-10.0, 5.0, np.pi - 0.3])
    _, b = rotate(pt, box, np.pi / 2)
    assert np.allclose(b[0, [0, 1, 6]], [-5.0, 10.0, 0.3 + np.pi / 2], atol=1e-5)


@pytest.fixture(scope="module")
def train_split(tiny_cache):
    return tiny_cache("train")


@pytest.mark.parametrize("remove", [False, True])
def test_gt_aug_pastes_objects_without_collisions(train_split, remove):
    cfg, split = train_split
    frame = CacheSplit(split).read_frame(0)
    lab = frame.labels
    aug = AugmentConfig(gt_aug_samples=(6, 6, 3), gt_aug_min_points=1, gt_aug_remove_points=remove)
    sampler = GTSampler(split, aug)
    # A cloud over the whole scene, so that the pasted boxes hold scene points too.
    cloud = np.random.default_rng(1).uniform([-30, -30, -1, 0, 0], [30, 30, 3, 1, 1], (20000, 5)).astype(np.float32)
    scene = np.concatenate([frame.points, cloud])
    points, boxes, types, pasted_n = sampler.sample(frame.frame_id, scene, lab["boxes"],
                                                    lab["label"].astype(np.int64), np.random.default_rng(0))
    m = len(lab["boxes"])
    new = boxes[m:]
    assert len(new) > 0 and len(pasted_n) == len(new) and set(types[m:].tolist()) <= {1, 2, 4}
    assert np.allclose(boxes[:m], lab["boxes"])
    iou = iou_matrix(new, boxes[:m], mode="bev")
    assert (iou == 0).all()
    among = iou_matrix(new, new, mode="bev")
    assert (among[~np.eye(len(new), dtype=bool)] == 0).all()
    inside = points_in_boxes_mask(points[:, :3], new, margin=0.01).sum(0)
    scene_inside = points_in_boxes_mask(scene[:, :3], new, margin=0.01).any(1)
    assert scene_inside.any()  # the test can tell the two apart
    if remove:
        # OpenPCDet: every pasted box holds exactly its own object's points.
        assert np.array_equal(inside, pasted_n)
        assert len(points) == len(scene) - scene_inside.sum() + pasted_n.sum()
    else:
        # The released code: the scene's points stay, the object's are added on top.
        assert (inside >= pasted_n).all() and (inside > pasted_n).any()
        assert len(points) == len(scene) + pasted_n.sum()
        np.testing.assert_array_equal(points[:len(scene)], scene)
    # Existing objects keep their points.
    old_before = points_in_boxes_mask(scene[:, :3], lab["boxes"]).sum(0)
    old_after = points_in_boxes_mask(points[:, :3], lab["boxes"]).sum(0)
    assert np.array_equal(old_before, old_after)


def test_dataset_augmentation_is_seeded_by_epoch_and_fades(train_split):
    cfg, split = train_split
    aug = dataclasses.replace(cfg.train.augment, gt_aug_min_points=1, gt_aug_fade_epochs=1)
    ds = CacheDataset(split, cfg.voxel, cfg.model.max_voxels_train, augment=aug, seed=5)
    plain = CacheDataset(split, cfg.voxel, cfg.model.max_voxels_train)
    a0, a0_again, a1 = ds[(0, 0)], ds[(0, 0)], ds[(0, 1)]
    assert np.array_equal(a0.boxes, a0_again.boxes) and np.array_equal(a0.voxel_coords, a0_again.voxel_coords)
    assert not np.array_equal(a0.boxes, a1.boxes)
    span = RunSpan(total_steps=3, steps_per_epoch=1, fade_epochs=1)  # 3 epochs, the last one faded
    assert span.gt_aug(0, 0) and span.gt_aug(1, 0) and not span.gt_aug(2, 0)
    n_plain = len(plain[0].boxes)
    assert len(a0.boxes) > n_plain  # pasted objects
    faded = ds[(0, 2, 0, span.gt_aug(2, 0))]  # last epoch: global augmentation only
    assert len(faded.boxes) <= n_plain + 0 and len(faded.boxes) >= n_plain - 2


def test_fractional_fade_starts_within_the_last_epoch(train_split):
    """A fade of 1/6 epoch: steps before 5/6 of the last epoch still paste objects, steps after
    do not."""
    cfg, split = train_split
    aug = dataclasses.replace(cfg.train.augment, gt_aug_min_points=1, gt_aug_fade_epochs=1 / 6)
    ds = CacheDataset(split, cfg.voxel, cfg.model.max_voxels_train, augment=aug, seed=5)
    span = RunSpan(total_steps=3 * 12, steps_per_epoch=12, fade_epochs=aug.gt_aug_fade_epochs)
    assert span.gt_aug(1, 11) and span.gt_aug(2, 9)
    assert not span.gt_aug(2, 10) and not span.gt_aug(2, 11)
    # The sampler marks each key from the span; the dataset pastes only where marked.
    keys = [b[0] for b in EpochBatchSampler(12, 1, 0, epoch=2, shuffle=False, span=lambda: span)]
    assert [k[3] for k in keys] == [span.gt_aug(2, s) for s in range(12)] and keys[9][3] and not keys[10][3]
    n_plain = len(CacheDataset(split, cfg.voxel, cfg.model.max_voxels_train)[0].boxes)
    assert len(ds[(0, 2, 9, True)].boxes) > n_plain >= len(ds[(0, 2, 10, False)].boxes) - 0


def test_gt_aug_fill_samples_n_minus_the_frames_objects(train_split):
    """The code pastes N minus the class's objects already in the frame ("fill"); "fixed"
    pastes N whatever the frame holds."""
    from conquer.classes import CLASS_TYPES

    cfg, split = train_split
    frame = CacheSplit(split).read_frame(0)
    types = frame.labels["label"].astype(np.int64)
    existing = int((types == CLASS_TYPES[0]).sum())
    assert existing >= 1
    n = existing + 2
    counts = {}
    for mode in ("fill", "fixed"):
        aug = dataclasses.replace(cfg.train.augment, gt_aug_min_points=1, gt_aug_samples=(n, 0, 0), gt_aug_count=mode)
        # The frame's label types with no box in the way: only overlaps among the drawn
        # candidates themselves can drop one.
        _, _, out_types, _ = GTSampler(split, aug).sample("other/0", np.zeros((0, 5), np.float32),
                                                         np.zeros((0, 7), np.float32), types, np.random.default_rng(0))
        counts[mode] = int((out_types[len(types):] == CLASS_TYPES[0]).sum())
    assert 1 <= counts["fill"] <= n - existing == 2
    assert counts["fixed"] > 2


def test_the_dataset_reads_the_points_or_the_voxels_it_uses(train_split, monkeypatch):
    """Augmented training reads the points (it re-voxelizes them), the plain path the voxels; the one
    left out is never read."""
    cfg, split = train_split
    reads = []
    real = CacheSplit.read_frame

    def spy(self, key, points=True, voxels=True):
        frame = real(self, key, points=points, voxels=voxels)
        reads.append((frame.points is not None, frame.voxel_coords is not None))
        return frame

    monkeypatch.setattr(CacheSplit, "read_frame", spy)
    aug = dataclasses.replace(cfg.train.augment, gt_aug=False)
    assert len(CacheDataset(split, cfg.voxel, cfg.model.max_voxels_train, augment=aug)[0].voxel_coords) > 0
    assert len(CacheDataset(split, cfg.voxel, cfg.model.max_voxels_train)[0].voxel_coords) > 0
    assert reads == [(True, False), (False, True)]


def test_the_queue_hands_out_a_shuffled_list_and_the_remainder_at_its_end():
    """The released code's BatchSampler._sample: the next N; the draw reaching the end gets only
    what is left, then the list is reshuffled (every object once per pass)."""
    from conquer.data.augment import _Queue

    q = _Queue(np.arange(10), np.random.default_rng(0))
    draws = [q.take(4), q.take(4), q.take(4)]
    assert [len(d) for d in draws] == [4, 4, 2]  # 8 + 4 >= 10: the remainder only
    assert sorted(np.concatenate(draws).tolist()) == list(range(10))
    second = np.concatenate([q.take(4), q.take(4), q.take(4)])
    assert sorted(second.tolist()) == list(range(10)) and not np.array_equal(second, np.arange(10))


def test_queue_sampling_keeps_the_later_of_two_touching_candidates(train_split, monkeypatch):
    """db_sampler.py:176-204: a candidate touching another still in play is dropped, so of two
    touching candidates the later stays; one touching a box of the scene is dropped."""
    from conquer.classes import CLASS_TYPES
    from conquer.data.augment import _ClassBank

    cfg, split = train_split
    box = np.array([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], np.float32)
    bank_boxes = np.stack([box, box + [1, 0, 0, 0, 0, 0, 0], box + [20, 0, 0, 0, 0, 0, 0],
                           box + [40, 0, 0, 0, 0, 0, 0]]).astype(np.float32)  # 0 and 1 touch
    bank = _ClassBank(bank_boxes, np.array(["a", "b", "c", "d"], dtype=object), np.arange(5) * 2,
                      np.zeros((8, 5), np.float32))
    aug = AugmentConfig(gt_aug_samples=(4, 0, 0), gt_aug_count="fixed", gt_aug_sampling="queue")
    sampler = GTSampler(split, aug)
    monkeypatch.setattr(sampler, "_load", lambda: {CLASS_TYPES[0]: bank})
    monkeypatch.setattr(sampler, "_queue", lambda code, n: type("Q", (), {"take": lambda self, k: np.arange(4)})())
    scene = np.array([box + [40, 0, 0, 0, 0, 0, 0]], np.float32)  # touches candidate 3
    _, boxes, _, _ = sampler.sample("x", np.zeros((0, 5), np.float32), scene, np.array([CLASS_TYPES[0]]),
                                    np.random.default_rng(0))
    np.testing.assert_allclose(boxes[1:], bank_boxes[[1, 2]])


def test_queue_sampling_pastes_without_collisions_and_moves_on(train_split):
    """The released code's queues: pasted boxes touch neither the scene's boxes nor each other,
    each holds its own object's points, and the next frame gets the queue's next objects."""
    cfg, split = train_split
    frame = CacheSplit(split).read_frame(0)
    lab = frame.labels
    aug = AugmentConfig(gt_aug_samples=(6, 6, 3), gt_aug_min_points=1, gt_aug_sampling="queue")
    sampler = GTSampler(split, aug)
    none = np.zeros((0, 5), np.float32)
    _, boxes, _, pasted_n = sampler.sample(frame.frame_id, none, lab["boxes"], lab["label"].astype(np.int64),
                                           np.random.default_rng(0))
    m = len(lab["boxes"])
    new = boxes[m:]
    assert len(new) > 0 and len(pasted_n) == len(new)
    assert (iou_matrix(new, boxes[:m], mode="bev") == 0).all()
    assert (iou_matrix(new, new, mode="bev")[~np.eye(len(new), dtype=bool)] == 0).all()
    again = sampler.sample(frame.frame_id, none, lab["boxes"], lab["label"].astype(np.int64), np.random.default_rng(0))
    fresh = GTSampler(split, aug).sample(frame.frame_id, none, lab["boxes"], lab["label"].astype(np.int64),
                                         np.random.default_rng(0))
    assert np.array_equal(fresh[1], boxes)  # a new process starts the same queues
    assert not np.array_equal(again[1], boxes)  # the same frame, the queue's next objects


def test_the_augmentor_runs_the_configured_steps_in_their_order():
    from conquer.data.augment import flip, rotate, scale
    from conquer.errors import ConfigError

    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform(-20, 20, (400, 3)), np.zeros((400, 2))], 1).astype(np.float32)
    boxes = np.array([[3.0, -4.0, 0.5, 4.0, 2.0, 1.6, 0.3]], np.float32)
    n = np.ones(1, np.int64)
    names = [s.name for s in build_augmentor(AugmentConfig(steps=("scale", "flip"), gt_aug=False), ".", 0).steps]
    assert names == ["scale", "flip"]
    # The default order is GT-Aug, flip, rotation, scaling, drawing from one generator in that order.
    cfg = AugmentConfig(gt_aug=False, flip_prob=0.5)
    got = build_augmentor(cfg, ".", 0)(Scene(points, boxes, n, n), "f", np.random.default_rng(7))
    draw = np.random.default_rng(7)
    p, b = points, boxes
    for axis in cfg.flip_axes:
        if draw.random() < cfg.flip_prob:
            p, b = flip(p, b, axis)
    p, b = rotate(p, b, float(draw.uniform(*cfg.rotation_range)))
    p, b = scale(p, b, float(draw.uniform(*cfg.scale_range)))
    assert np.array_equal(got.points, p) and np.array_equal(got.boxes, b)
    # Another order is another augmentation (the steps do not commute on the same draws).
    other = build_augmentor(AugmentConfig(gt_aug=False, steps=("scale", "rotate", "flip")), ".", 0)(
        Scene(points, boxes, n, n), "f", np.random.default_rng(7))
    assert not np.array_equal(other.points, got.points)
    with pytest.raises(ConfigError, match="each step at most once"):
        AugmentConfig(steps=("flip", "flip"))
    with pytest.raises(ConfigError, match="train.augment.steps"):
        AugmentConfig(steps=("shear",))
