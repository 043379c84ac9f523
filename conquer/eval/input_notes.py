"""What eval tells about its inputs besides the metrics: the ground-truth boxes it left out
(WOD excludes boxes without lidar points) and a selection that keeps nothing."""

from __future__ import annotations

import numpy as np

from conquer.classes import CLASS_NAMES, CLASS_TYPES
from conquer.eval.loading import Boxes


def ground_truth_counts(gt: Boxes) -> dict:
    """metrics.json's ``meta.ground_truth_boxes``: evaluated-class GT boxes and those excluded
    for having zero points, in all and per class."""
    zero = gt.num_points <= 0
    by_class = {}
    for name, code in zip(CLASS_NAMES, CLASS_TYPES):
        c = gt.label == code
        by_class[name] = {"boxes": int(c.sum()), "excluded_zero_points": int((c & zero).sum())}
    return {"boxes": int(len(gt.label)), "excluded_zero_points": int(zero.sum()), "by_class": by_class}


def ground_truth_line(counts: dict) -> str:
    """One line of :func:`ground_truth_counts`, e.g. ``ground truth: 1,234 boxes, 56 with
    zero points excluded (as WOD does): Vehicle 30, Pedestrian 20, Cyclist 6``."""
    head = f"ground truth: {counts['boxes']:,} boxes"
    if not counts["excluded_zero_points"]:
        return head + ", none with zero points"
    per_class = ", ".join(f"{name} {c['excluded_zero_points']:,}" for name, c in counts["by_class"].items())
    return f"{head}, {counts['excluded_zero_points']:,} with zero points excluded (as WOD does): {per_class}"


def nothing_selected_note(score: np.ndarray, score_threshold: float) -> str | None:
    """A note when predictions exist but every one scores below the threshold (all metrics
    would be silent zeros); None otherwise."""
    if len(score) == 0:
        return None
    best = float(score.max())
    # The same float32 comparison as the selection's.
    if best >= np.float32(score_threshold):
        return None
    return f"every prediction scores below --score-threshold {score_threshold:g} (max {best:.3g}): nothing selected"
