"""Training augmentation as a configured list of named steps (OpenPCDet's ``DataAugmentor``):
``train.augment.steps`` says which run and in which order (paper / code: GT-Aug, then a global
flip, rotation and scaling). Each step takes and returns a :class:`Scene`; the randomness is
the generator the dataset seeds per (seed, epoch, frame), drawn step after step, so loader
workers and resumed runs augment alike. The transforms themselves are :mod:`conquer.data.augment`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from conquer.config import AugmentConfig
from conquer.data.augment import GTSampler, flip, rotate, scale


@dataclass
class Scene:
    """One frame as the steps see it."""

    points: np.ndarray  # [N, 5] x, y, z, intensity, elongation
    boxes: np.ndarray  # [M, 7] float32
    types: np.ndarray  # [M] int64 WOD type codes
    num_points: np.ndarray  # [M] int64 points inside each box


class GTAug:
    """Paste objects of the split's GT database (:class:`~conquer.data.augment.GTSampler`). Its
    fade: no pasting in the run's last ``fade_epochs`` epochs; the batch sampler marks each
    sample key with whether it pastes (the run's span knows where the run ends)."""

    name = "gt_aug"

    def __init__(self, sampler: GTSampler, fade_epochs: float):
        self.sampler, self.fade_epochs = sampler, fade_epochs

    def __call__(self, scene: Scene, frame_id: str, rng: np.random.Generator) -> Scene:
        points, boxes, types, pasted = self.sampler.sample(frame_id, scene.points, scene.boxes, scene.types, rng)
        return Scene(points, boxes, types, np.concatenate([scene.num_points, pasted]))


class RandomFlip:
    """Mirror across each of ``axes`` with probability ``prob``."""

    name = "flip"

    def __init__(self, axes: tuple[str, ...], prob: float):
        self.axes, self.prob = axes, prob

    def __call__(self, scene: Scene, frame_id: str, rng: np.random.Generator) -> Scene:
        points, boxes = scene.points, scene.boxes
        for axis in self.axes:
            if rng.random() < self.prob:
                points, boxes = flip(points, boxes, axis)
        return replace(scene, points=points, boxes=boxes)


class _DrawnTransform:
    """A global transform by a value drawn from ``(lo, hi)`` (none when the range is empty)."""

    name = ""

    def __init__(self, lo: float, hi: float):
        self.lo, self.hi = lo, hi

    @staticmethod
    def transform(points: np.ndarray, boxes: np.ndarray, value: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def __call__(self, scene: Scene, frame_id: str, rng: np.random.Generator) -> Scene:
        if self.hi <= self.lo:
            return scene
        points, boxes = self.transform(scene.points, scene.boxes, float(rng.uniform(self.lo, self.hi)))
        return replace(scene, points=points, boxes=boxes)


class GlobalRotation(_DrawnTransform):
    """Rotate the scene about z by an angle (radians) drawn from the range."""

    name = "rotate"
    transform = staticmethod(rotate)


class GlobalScaling(_DrawnTransform):
    """Scale the scene about the origin by a factor drawn from the range."""

    name = "scale"
    transform = staticmethod(scale)


class Augmentor:
    """The configured steps, in order."""

    def __init__(self, steps: list):
        self.steps = steps

    @property
    def gt_aug(self) -> GTAug | None:
        """The GT-Aug step, where it is configured."""
        return next((s for s in self.steps if isinstance(s, GTAug)), None)

    def __call__(self, scene: Scene, frame_id: str, rng: np.random.Generator, gt_aug: bool = True) -> Scene:
        """Every step on ``scene``; ``gt_aug`` False (the fade) skips GT-Aug."""
        for step in self.steps:
            if gt_aug or not isinstance(step, GTAug):
                scene = step(scene, frame_id, rng)
        return scene


def build_augmentor(cfg: AugmentConfig, split_dir: str | Path, seed: int) -> Augmentor:
    """``train.augment``'s steps for a training split (GT-Aug reads its GT database, ``seed``: its queues')."""
    makers = {
        "gt_aug": lambda: GTAug(GTSampler(split_dir, cfg, seed), cfg.gt_aug_fade_epochs) if cfg.gt_aug else None,
        "flip": lambda: RandomFlip(cfg.flip_axes, cfg.flip_prob),
        "rotate": lambda: GlobalRotation(*cfg.rotation_range),
        "scale": lambda: GlobalScaling(*cfg.scale_range),
    }
    return Augmentor([s for s in (makers[name]() for name in cfg.steps) if s is not None])
