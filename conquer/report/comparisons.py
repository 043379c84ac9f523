"""Models compared pairwise beyond the paper's claims: any models evaluated on the same segments (two
frameworks' exports, say), each difference with its paired segment-bootstrap interval.

For each selection that two or more models were evaluated at, every model is compared with the first
one found (the reference), on each figure of :data:`COMPARED`: ``figure(B) - figure(A)`` of the
seed-averaged figures, its 95 % interval from resampling segments, both sides on the same resample
(:func:`conquer.eval.bootstrap.paired_bootstrap`), and no reading but ``unequal training`` when the two
were trained for other numbers of steps or epochs, as in the claims. Pairs of the paper's two families
alone are left to the claims table.
"""

from __future__ import annotations

from conquer.errors import ConquerError, DataError
from conquer.eval.bootstrap import DEFAULT_RESAMPLES, DEFAULT_SEED, Interval, paired_bootstrap
from conquer.eval.segment_counts import FILE_NAME
from conquer.report.collect import EvalRecord
from conquer.report.seed_counts import CountsCache, default_group, has_counts, seed_mean
from conquer.report.tables import Table, seeds_cell
from conquer.report.training import unequal_training

#: The figures compared, and whether each prints in points (x 100).
COMPARED: tuple[tuple[str, bool], ...] = (("mAPH/L2", True), ("mAP/L2", True), ("predictions/scene", False),
                                         ("duplicate FP/scene", False))
_PAPER_FAMILIES = frozenset({"ConQueR", "Voxel-DETR"})


def _reading(iv: Interval) -> str:
    if iv.low <= 0.0 <= iv.high:
        return "no difference shown (the interval contains 0)"
    return "B higher" if iv.low > 0.0 else "B lower"


def _by_selection(records: list[EvalRecord]) -> list[list[list[EvalRecord]]]:
    """Per selection, one seed group per model (its family-default run with the most seeds), the models
    in the order they were found."""
    out = []
    for selection in dict.fromkeys(r.selection_id for r in records if not r.diff):
        models = dict.fromkeys(r.model_label for r in records if r.selection_id == selection and not r.diff)
        out.append([default_group(records, model, selection) for model in models])
    return out


def comparisons_table(records: list[EvalRecord], resamples: int = DEFAULT_RESAMPLES,
                      seed: int = DEFAULT_SEED) -> Table | None:
    """One row per (selection, model compared with the reference, figure); None without such a pair."""
    t = Table("Model comparisons (paired segment bootstrap, 95 % interval)",
              ["selection", "A (reference)", "B", "seeds", "figure", "A", "B", "B - A", "95 % interval", "reading",
               "segments"],
              note=f"Each row: figure(B) - figure(A), figures averaged over seeds; interval from {resamples} "
                   f"resamples of the evaluated segments (bootstrap seed {seed}), both sides on the same resample. "
                   "unequal training: the two were trained for other numbers of steps or epochs (no reading). "
                   "mAP / mAPH in points (x100).")
    counts = CountsCache()
    for groups in _by_selection(records):
        labels = {g[0].model_label for g in groups}
        if len(groups) < 2 or labels <= _PAPER_FAMILIES:
            continue
        for other in groups[1:]:
            t.rows.extend(_rows(groups[0], other, counts, resamples, seed))
    return t if t.rows else None


def _rows(ga: list[EvalRecord], gb: list[EvalRecord], counts: CountsCache, resamples: int, seed: int
          ) -> list[list[str]]:
    head = [ga[0].selection_label, ga[0].model_label, gb[0].model_label, f"{seeds_cell(ga)} / {seeds_cell(gb)}"]
    if not has_counts(ga, gb):
        return [[*head, "-", "-", "-", "-", "-", f"not computed: no {FILE_NAME}", "-"]]
    try:
        ca, cb = counts(ga), counts(gb)
        ivs = paired_bootstrap(ca, cb, stats=tuple(f for f, _ in COMPARED), resamples=resamples, seed=seed)
    except (ConquerError, DataError) as exc:
        return [[*head, "-", "-", "-", "-", "-", f"not computed: {exc}", "-"]]
    unequal = unequal_training(ga, gb)
    rows = []
    for figure, percent in COMPARED:
        scale = 100.0 if percent else 1.0
        iv = ivs[figure]
        rows.append([*head, figure, f"{seed_mean(ca, figure) * scale:.1f}", f"{seed_mean(cb, figure) * scale:.1f}",
                     f"{iv.estimate * scale:+.1f}", f"[{iv.low * scale:+.1f}, {iv.high * scale:+.1f}]",
                     unequal or _reading(iv), str(len(ca[0].segments))])
    return rows
