"""`conquer eval` on a WOD Objects pair (predictions .bin, ground truth .bin) gives the official numbers:
the files read by the official protos with compute_detection_metrics_main's rules, scored by the
official op."""

from __future__ import annotations

import numpy as np
import pytest

from conquer.classes import CLASS_NAMES
from conquer.eval.evaluate import run_eval
from conquer.eval.official_backend import official_metrics
from conquer.eval.selection import EvalConfig, Selection
from tests.reference.conftest import run_reference
from tests.support.objects_files import box_table, write_objects
from tests.support.stress_frames import random_frames

pytestmark = pytest.mark.reference
TOL = 1e-3
WOD_NAMES = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST"}


def test_objects_pair_matches_the_official_tool(tmp_path, reference_python):
    d = random_frames(200, seed=31)
    fids = [f"segment-{i // 50}_0000/{1_557_845_339_697_530 + 100_000 * i}" for i in range(200)]
    gt = box_table([fids[i] for i in d["gt_frame"]], d["gt_box"].astype(np.float64), d["gt_type"],
                   num_points=d["gt_num_points"], difficulty=d["gt_difficulty"],
                   id=[f"g{i}" for i in range(len(d["gt_frame"]))])
    pred = box_table([fids[i] for i in d["pd_frame"]], d["pd_box"].astype(np.float64), d["pd_type"],
                     score=d["pd_score"])
    write_objects(gt, tmp_path / "gt.bin", ground_truth=True)
    write_objects(pred, tmp_path / "pred.bin")
    run_reference(reference_python, "official_objects_arrays.py", str(tmp_path / "pred.bin"),
                  str(tmp_path / "gt.bin"), str(tmp_path / "arrays.npz"))
    arrays = dict(np.load(tmp_path / "arrays.npz"))
    off = official_metrics(arrays)
    ours = run_eval(tmp_path / "pred.bin", tmp_path / "out", EvalConfig(Selection(score_threshold=0.0)),
                    ground_truth=tmp_path / "gt.bin").variants["all"]
    assert ours["meta"]["frames"] == len(np.unique(np.r_[arrays["pd_frame"], arrays["gt_frame"]]))
    bad, compared, worst = [], 0, 0.0
    for level in (1, 2):
        for name in CLASS_NAMES:
            theirs = off[f"OBJECT_TYPE_TYPE_{WOD_NAMES[name]}_LEVEL_{level}"]
            mine = ours[f"LEVEL_{level}"][name]
            for m in ("AP", "APH"):
                compared += 1
                worst = max(worst, abs(mine[m] - theirs[m]))
                if abs(mine[m] - theirs[m]) > TOL:
                    bad.append(f"{name} L{level} {m}: ours {mine[m]:.6f} official {theirs[m]:.6f}")
        for shard, block in ours["range"].items():
            for name in CLASS_NAMES:
                theirs = off[f"RANGE_TYPE_{WOD_NAMES[name]}_{shard}_LEVEL_{level}"]
                if block[f"LEVEL_{level}"][name] is not None:
                    compared += 1
                    if abs(block[f"LEVEL_{level}"][name]["AP"] - theirs["AP"]) > TOL:
                        bad.append(f"{name} {shard} L{level} AP")
    assert not bad, "\n".join(bad)
    assert compared >= 24 and 0.2 < ours["LEVEL_2"]["mAP"] < 0.95
    print(f"largest AP / APH difference to the official tool: {worst:.2e} over {compared} figures")
