"""Where a scene's objects stand: rejection sampling of non-overlapping BEV discs."""

from __future__ import annotations

import numpy as np

from conquer.synth.presets import SynthPreset

_TRIES = 200  # rejection-sampling attempts before a placement gives up


class Placer:
    """Rejection sampling of non-overlapping BEV discs inside the scene annulus.

    Keeps the ego's lane and the no-label zone (grown by 1 m) free, and remembers every
    disc it placed so later ones do not overlap them.
    """

    def __init__(self, rng: np.random.Generator, preset: SynthPreset, nlz: np.ndarray | None, ego_heading: float):
        self.rng, self.preset = rng, preset
        self.ego_dir = np.array([np.cos(ego_heading), np.sin(ego_heading)])
        self.xy: list[np.ndarray] = []
        self.r: list[float] = []
        self.nlz_box = None if nlz is None else (nlz.min(axis=0) - 1.0, nlz.max(axis=0) + 1.0)

    def free(self, xy: np.ndarray, radius: float) -> bool:
        """Whether a disc of ``radius`` at ``xy`` [2] overlaps nothing placed or kept free."""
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
        """Place a disc of ``radius``: anywhere in the annulus, or within ``spread`` of
        ``around`` [2]. Returns its centre [2], or None when no free spot was found."""
        p = self.preset
        for _ in range(_TRIES):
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
