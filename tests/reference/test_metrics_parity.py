"""Parity of `conquer eval`'s metric with the official WOD op (the acceptance gate)."""

from __future__ import annotations

import numpy as np
import pytest

from conquer.classes import CLASS_NAMES
from conquer.eval.evaluate import _ap_block, _range_of
from conquer.eval.loading import Boxes
from conquer.eval.official_backend import official_metrics
from conquer.eval.selection import EvalConfig, Selection
from conquer.eval.wod_metrics import effective_level
from tests.support.stress_frames import random_frames

pytestmark = pytest.mark.reference
TOL = 1e-3
WOD_NAMES = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST"}


def _ours(d: dict) -> tuple[dict, dict]:
    pred = Boxes(frame=d["pd_frame"], box=d["pd_box"], label=d["pd_type"], score=d["pd_score"])
    gt = Boxes(frame=d["gt_frame"], box=d["gt_box"], label=d["gt_type"], num_points=d["gt_num_points"],
               difficulty=d["gt_difficulty"], ids=np.arange(len(d["gt_frame"])))
    cfg = EvalConfig(Selection(score_threshold=0.0))
    main = _ap_block(pred, gt, cfg)
    ps, gs = _range_of(pred.box, cfg.range_edges), _range_of(gt.box, cfg.range_edges)
    ranges = {s: _ap_block(pred.take(ps == s), gt.take(gs == s), cfg) for s in range(3)}
    return main, ranges


def _official(d: dict, reference_python) -> dict:
    keep = d["gt_num_points"] > 0
    lvl = effective_level(d["gt_difficulty"], d["gt_num_points"])
    return official_metrics({
        "pd_box": d["pd_box"], "pd_type": d["pd_type"], "pd_score": d["pd_score"], "pd_frame": d["pd_frame"],
        "gt_box": d["gt_box"][keep], "gt_type": d["gt_type"][keep], "gt_frame": d["gt_frame"][keep],
        "gt_level": lvl[keep],
    })


def _compare(ours_block: dict, off: dict, key) -> list[str]:
    bad = []
    for level in (1, 2):
        for name in CLASS_NAMES:
            mine = ours_block[f"LEVEL_{level}"][name]
            theirs = off[key(name, level)]
            if mine is None:  # no GT of this class at this level: the official op says 0
                assert theirs["AP"] == 0.0
                continue
            for m in ("AP", "APH"):
                if abs(mine[m] - theirs[m]) > TOL:
                    bad.append(f"{key(name, level)} {m}: ours {mine[m]:.6f} official {theirs[m]:.6f}")
    return bad


@pytest.mark.parametrize("seed, frames", [(11, 320), (12, 150)])
def test_parity_with_official_op(seed, frames, reference_python):
    d = random_frames(frames, seed=seed)
    # The stress set has what the metric must survive: crowds, tiny / huge boxes, empty frames.
    assert (d["gt_num_points"] == 0).any() and (d["gt_box"][:, 3] < 0.02).any() and (d["pd_box"][:, 3] > 1e6).any()
    assert len(np.setdiff1d(np.arange(frames), d["gt_frame"])) > 0  # frames without GT
    main, ranges = _ours(d)
    off = _official(d, reference_python)
    bad = _compare(main, off, lambda n, L: f"OBJECT_TYPE_TYPE_{WOD_NAMES[n]}_LEVEL_{L}")
    shard = ["[0, 30)", "[30, 50)", "[50, +inf)"]
    for s in range(3):
        bad += _compare(ranges[s], off, lambda n, L, s=s: f"RANGE_TYPE_{WOD_NAMES[n]}_{shard[s]}_LEVEL_{L}")
    assert not bad, "\n".join(bad)
    # Not a trivially easy set: APs spread over a real range.
    aps = [main["LEVEL_2"][n]["AP"] for n in CLASS_NAMES]
    assert 0.2 < min(aps) and max(aps) < 0.95


def test_parity_on_hard_cases(reference_python):
    """Crowds only, heading flips, and scores tied exactly at the cutoffs."""
    d = random_frames(120, seed=21, gt_per_frame=30)
    ped = d["pd_type"] == 2
    d["pd_score"][ped] = np.round(d["pd_score"][ped], 2).astype(np.float32)  # all pedestrian scores on cutoffs
    d["pd_box"][::7, 6] += np.float32(np.pi)
    main, _ = _ours(d)
    off = _official(d, reference_python)
    bad = _compare(main, off, lambda n, L: f"OBJECT_TYPE_TYPE_{WOD_NAMES[n]}_LEVEL_{L}")
    assert not bad, "\n".join(bad)
