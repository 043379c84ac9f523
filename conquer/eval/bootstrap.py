"""Paired bootstrap over segments: a 95 % interval for the difference between two models.

Frames within a segment are correlated (the same objects, 0.1 s apart), so the unit of
resampling is the segment: each resample draws the evaluated segments with replacement,
and both models are scored on the same draw (paired). With several runs per model (seeds),
the statistic on a resample is the difference of the seed-averaged figures. A resample's
figures are sums of per-segment counts (:mod:`conquer.eval.segment_counts`), so they equal
a direct evaluation of the resampled frames; nothing is matched again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.errors import ConquerError
from conquer.eval.segment_counts import FIGURES, SegmentCounts, figures

DEFAULT_RESAMPLES = 1000
DEFAULT_SEED = 0


@dataclass(frozen=True)
class Interval:
    """The difference (B - A) on the evaluated set and its bootstrap percentile interval."""

    estimate: float
    low: float
    high: float
    resamples: int
    confidence: float = 0.95

    def verdict(self, larger_is_claimed: bool) -> str:
        """``holds`` / ``does not hold`` / ``undecided`` (the interval contains 0) for a claim
        that the difference is > 0 (``larger_is_claimed``) or < 0."""
        if self.low <= 0.0 <= self.high:
            return "undecided"
        positive = self.low > 0.0
        return "holds" if positive == larger_is_claimed else "does not hold"


def resample_weights(n_segments: int, resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> np.ndarray:
    """Multiplicity of each segment in each resample [resamples, n_segments] (rows sum to n_segments)."""
    if n_segments < 1:
        raise ConquerError("the bootstrap needs at least one segment")
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, n_segments, size=(resamples, n_segments))
    offsets = np.arange(resamples)[:, None] * n_segments
    return np.bincount((draws + offsets).ravel(), minlength=resamples * n_segments).reshape(resamples, n_segments)


def _aligned(runs: list[SegmentCounts]) -> list[str]:
    """The common segment order; every run must have been evaluated on the same segments."""
    segments = runs[0].segments
    for r in runs[1:]:
        if sorted(r.segments) != sorted(segments):
            raise ConquerError("paired bootstrap: the runs were evaluated on different segments "
                               f"({len(segments)} vs {len(r.segments)}); evaluate both on the same split")
    return segments


def _positions(c: SegmentCounts, segments: list[str]) -> np.ndarray:
    """Where each of the run's segments stands in the common order: ``weights[positions]``
    are the common weights in the run's own order."""
    index = {s: j for j, s in enumerate(segments)}
    return np.array([index[s] for s in c.segments])


def _seed_mean(runs: list[SegmentCounts], positions: list[np.ndarray], weights: np.ndarray | None,
               names: tuple[str, ...]) -> dict[str, float | None]:
    per_run = [figures(r, None if weights is None else weights[p], names) for r, p in zip(runs, positions)]
    out: dict[str, float | None] = {}
    for k in names:
        vals = [f[k] for f in per_run]
        out[k] = None if any(v is None for v in vals) else float(np.mean(vals))
    return out


def paired_bootstrap(
    a: list[SegmentCounts],
    b: list[SegmentCounts],
    stats: tuple[str, ...] = ("mAPH/L2", "duplicate FP/scene", "predictions/scene"),
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
    confidence: float = 0.95,
) -> dict[str, Interval]:
    """Interval of ``figure(B) - figure(A)`` (each averaged over its runs) for each of ``stats``.

    ``a`` / ``b``: the per-segment counts of each model's runs (one per seed), all on the
    same segments. Resamples where a figure is undefined (a class's GTs all drawn out of a
    level) are left out of that figure's interval.
    """
    if not a or not b:
        raise ConquerError("paired bootstrap: each side needs at least one run")
    unknown = [s for s in stats if s not in FIGURES]
    if unknown:
        raise ConquerError(f"unknown figure(s) {', '.join(unknown)} (known: {', '.join(FIGURES)})")
    segments = _aligned(a + b)
    pos_a = [_positions(r, segments) for r in a]
    pos_b = [_positions(r, segments) for r in b]
    W = resample_weights(len(segments), resamples, seed)
    full_a, full_b = _seed_mean(a, pos_a, None, stats), _seed_mean(b, pos_b, None, stats)
    diffs = {s: [] for s in stats}
    for w in W:
        fa, fb = _seed_mean(a, pos_a, w, stats), _seed_mean(b, pos_b, w, stats)
        for s in stats:
            if fa[s] is not None and fb[s] is not None:
                diffs[s].append(fb[s] - fa[s])
    tail = 100 * (1 - confidence) / 2
    out = {}
    for s in stats:
        if full_a[s] is None or full_b[s] is None or not diffs[s]:
            raise ConquerError(f"paired bootstrap: {s} is undefined on the evaluated segments")
        d = np.asarray(diffs[s])
        lo, hi = np.percentile(d, [tail, 100 - tail])
        out[s] = Interval(full_b[s] - full_a[s], float(lo), float(hi), len(d), confidence)
    return out
