"""The paper's claims, measured: each a paired segment-bootstrap interval and a verdict.

A claim compares two seed groups evaluated on the same segments (two models, or one model
with and without NMS); the statistic is ``figure(B) - figure(A)`` of the seed-averaged
figures, its 95 % interval from resampling segments (:mod:`conquer.eval.bootstrap`). The
verdict says what the interval says: ``holds`` (it excludes 0 on the claimed side),
``does not hold`` (it excludes 0 on the other side) or ``undecided`` (it contains 0); no
verdict but ``unequal training (X vs Y steps)`` when the two sides were trained for other
numbers of steps or epochs (:mod:`conquer.report.training`).
"""

from __future__ import annotations

from dataclasses import dataclass

from conquer.errors import ConquerError, DataError
from conquer.eval.bootstrap import DEFAULT_RESAMPLES, DEFAULT_SEED, paired_bootstrap
from conquer.eval.segment_counts import SegmentCounts
from conquer.eval.selection import SCORE_01, SCORE_01_NMS_PED_CYC, TOP_300, Selection
from conquer.report.collect import EvalRecord
from conquer.report.paper import PAPER_L2, PAPER_PREDS_PER_SCENE
from conquer.report.seed_counts import CountsCache, default_group, has_counts, seed_mean
from conquer.report.tables import Table, seeds_cell
from conquer.report.training import unequal_training


@dataclass(frozen=True)
class Claim:
    """``figure(B) - figure(A)`` is claimed > 0 (``larger``) or < 0."""

    text: str
    paper: str
    figure: str  # a key of conquer.eval.segment_counts.FIGURES
    larger: bool
    a: tuple[str, Selection]  # (model label, selection)
    b: tuple[str, Selection]
    percent: bool = True  # AP-like figures print x 100


#: The selections: mAPH compared at top-300 without NMS for both (the same selection for
#: both models); duplicates and sparsity at score >= 0.1 (the paper's ConQueR setting);
#: NMS as the paper's best model applies it (ped, cyc at score >= 0.1).
def _paper_change(a: tuple[str, bool, bool], b: tuple[str, bool, bool], sep: str) -> str:
    """The paper's L2 mAPH from row ``a`` to row ``b`` of :data:`PAPER_L2`, e.g. ``+1.6 (67.7 vs 66.1)``."""
    va, vb = PAPER_L2[a]["mAPH"], PAPER_L2[b]["mAPH"]
    return f"{vb - va:+.1f} ({vb} vs {va})" if sep == "vs" else f"{vb - va:+.1f} (wide: {va} -> {vb})"


_PREDS = PAPER_PREDS_PER_SCENE
CLAIMS: tuple[Claim, ...] = (
    Claim("ConQueR >= Voxel-DETR in mAPH/L2",
          _paper_change(("Voxel-DETR", False, False), ("ConQueR", False, False), "vs"),
          "mAPH/L2", True,
          ("Voxel-DETR", TOP_300), ("ConQueR", TOP_300)),
    Claim("ConQueR has fewer duplicate FP/scene", "fewer (Fig. 1; ~60 % fewer FPs)", "duplicate FP/scene", False,
          ("Voxel-DETR", SCORE_01), ("ConQueR", SCORE_01), percent=False),
    Claim("ConQueR keeps fewer predictions/scene at score >= 0.1",
          f"{_PREDS['ConQueR']} (vs top-{_PREDS['Voxel-DETR']})",
          "predictions/scene", False,
          ("Voxel-DETR", SCORE_01), ("ConQueR", SCORE_01), percent=False),
    Claim("NMS on ped,cyc raises ConQueR's mAPH/L2",
          _paper_change(("ConQueR", True, False), ("ConQueR", True, True), "->"),
          "mAPH/L2", True,
          ("ConQueR", SCORE_01), ("ConQueR", SCORE_01_NMS_PED_CYC)),
)


def _fmt(v: float, percent: bool, signed: bool = True) -> str:
    v = 100 * v if percent else v
    return f"{v:+.1f}" if signed else f"{v:.1f}"


def claims_table(records: list[EvalRecord], resamples: int = DEFAULT_RESAMPLES,
                 seed: int = DEFAULT_SEED) -> Table | None:
    """One row per claim whose two sides were evaluated (with per-segment counts); None if none."""
    t = Table("Claims (paired segment bootstrap, 95 % interval)",
              ["claim", "paper", "A", "B", "seeds", "ours: B - A", "95 % interval", "verdict", "segments"],
              note=f"Each row: figure(B) - figure(A), figures averaged over seeds; interval from {resamples} "
                   f"resamples of the evaluated segments (bootstrap seed {seed}), both sides on the same resample. "
                   "holds / does not hold: the interval excludes 0 on the claimed / other side; undecided: it "
                   "contains 0; unequal training: the two sides were trained for other numbers of steps or epochs, "
                   "so the row compares training lengths as much as models (no verdict). mAPH in points (x100).")
    counts = CountsCache()
    for c in CLAIMS:
        ga, gb = default_group(records, *c.a), default_group(records, *c.b)
        if ga is None or gb is None or not has_counts(ga, gb):
            continue
        try:
            ca, cb = counts(ga), counts(gb)
            iv = paired_bootstrap(ca, cb, stats=(c.figure,), resamples=resamples, seed=seed)[c.figure]
        except (ConquerError, DataError) as exc:
            t.rows.append([c.text, c.paper, c.a[0], c.b[0], "-", "-", "-", f"not computed: {exc}", "-"])
            continue
        t.rows.append([
            c.text, c.paper, _side(ga, ca, c.a, c), _side(gb, cb, c.b, c),
            f"{seeds_cell(ga)} / {seeds_cell(gb)}", _fmt(iv.estimate, c.percent),
            f"[{_fmt(iv.low, c.percent)}, {_fmt(iv.high, c.percent)}]",
            unequal_training(ga, gb) or iv.verdict(c.larger),
            str(len(ca[0].segments)),
        ])
    return t if t.rows else None


def _side(group: list[EvalRecord], counts: list[SegmentCounts], side: tuple[str, Selection], claim: Claim) -> str:
    """``model (run), selection: value`` with the seed-mean figure."""
    value = seed_mean(counts, claim.figure)
    return f"{side[0]} ({group[0].label}), {side[1].label()}: {_fmt(value, claim.percent, signed=False)}"
