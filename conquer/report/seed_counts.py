"""What the claims and the model comparisons share: a model's family-default seed group at a selection,
the groups' per-segment counts (each file read once), and a figure averaged over a group's seeds."""

from __future__ import annotations

from pathlib import Path

from conquer.eval.segment_counts import FILE_NAME, SegmentCounts, figures, read_segment_counts
from conquer.eval.selection import Selection
from conquer.report.collect import EvalRecord, seed_groups


def default_group(records: list[EvalRecord], model: str, selection: Selection) -> list[EvalRecord] | None:
    """The family-default seed group of ``model`` at ``selection`` (the one with the most seeds)."""
    pool = [r for r in records if r.model_label == model and r.selection_id == selection and not r.diff]
    groups = seed_groups(pool)
    return max(groups, key=len) if groups else None


def has_counts(*groups: list[EvalRecord]) -> bool:
    """Whether every record of the groups has its per-segment counts."""
    return all((r.path / FILE_NAME).is_file() for g in groups for r in g)


class CountsCache:
    """The per-segment counts of seed groups: several rows share a side, so each file is read once."""

    def __init__(self) -> None:
        self._read: dict[Path, SegmentCounts] = {}

    def __call__(self, group: list[EvalRecord]) -> list[SegmentCounts]:
        for r in group:
            if r.path not in self._read:
                self._read[r.path] = read_segment_counts(r.path)
        return [self._read[r.path] for r in group]


def seed_mean(counts: list[SegmentCounts], figure: str) -> float:
    """``figure`` (a key of :data:`conquer.eval.segment_counts.FIGURES`) averaged over a group's seeds."""
    return sum(figures(x, names=(figure,))[figure] for x in counts) / len(counts)
