"""Seed groups (mean±std rows) and the claims table (bootstrap verdicts) from real eval folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.box_table import BOX_COLUMNS, write_ground_truth
from conquer.config import load_config
from conquer.eval.evaluate import run_eval
from conquer.eval.selection import EvalConfig, Selection
from conquer.report.collect import collect, seed_groups
from conquer.report.report import make_report
from tests.support.stress_frames import random_frames

REPO = Path(__file__).resolve().parents[2]
N_FRAMES, PER_SEGMENT = 48, 6


def _gt_and_pred(seed: int) -> tuple[pa.Table, pa.Table, list[str]]:
    d = random_frames(N_FRAMES, seed=seed)
    fids = [f"seg{i // PER_SEGMENT:02d}/{1000 + i}" for i in range(N_FRAMES)]
    gt = pa.table({"frame_id": [fids[i] for i in d["gt_frame"]],
                   **{c: d["gt_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                   "label": d["gt_type"], "num_points": d["gt_num_points"], "difficulty": d["gt_difficulty"]})
    # Predictions: each GT found once (slightly off), with high scores.
    rng = np.random.default_rng(seed)
    box = d["gt_box"].copy()
    box[:, :2] += rng.normal(0, 0.05, (len(box), 2))
    pred = pa.table({"frame_id": gt.column("frame_id"), **{c: box[:, k] for k, c in enumerate(BOX_COLUMNS)},
                     "score": rng.uniform(0.5, 0.95, len(box)).astype(np.float32), "label": d["gt_type"]})
    return gt, pred, fids


def _with_duplicates(pred: pa.Table, fraction: float, seed: int) -> pa.Table:
    """Add a shifted lower-scored copy of a fraction of the predictions (duplicate FPs)."""
    rng = np.random.default_rng(seed)
    keep = rng.random(pred.num_rows) < fraction
    dup = pred.filter(pa.array(keep))
    x = dup.column("x").to_numpy() + 0.1
    dup = dup.set_column(dup.column_names.index("x"), "x", pa.array(x.astype(np.float32)))
    s = (dup.column("score").to_numpy() * 0.5).astype(np.float32)
    dup = dup.set_column(dup.column_names.index("score"), "score", pa.array(s))
    return pa.concat_tables([pred.cast(dup.schema), dup])


def _run(tmp: Path, name: str, config: str, seed: int, pred: pa.Table, training: dict | None = None,
         root: str = "evals") -> None:
    cfg = load_config(REPO / "configs" / config, {"train.seed": seed})
    pq.write_table(pred, tmp / f"{name}.parquet")
    meta = {"checkpoint": f"runs/{name}/checkpoints/last.pt", "checkpoint_step": 10, "config_sha256": name,
            "config_name": cfg.name, "config": cfg.to_dict()}
    if training is not None:
        meta["training"] = training
    for sel in (EvalConfig(Selection(score_threshold=0.0, top_n=300)),
                EvalConfig(Selection(score_threshold=0.1, nms_classes=("ped", "cyc")))):
        run_eval(tmp / f"{name}.parquet", tmp / root / name / sel.selection.variant_name(), sel,
                 ground_truth=tmp / "gt.parquet", meta=meta)


@pytest.fixture
def evals(tmp_path):
    gt, pred, fids = _gt_and_pred(seed=1)
    write_ground_truth(gt, fids, tmp_path / "gt.parquet")
    for seed in (0, 1):
        # Voxel-DETR: many duplicates; ConQueR: few (both otherwise the same detections).
        _run(tmp_path, f"vd_s{seed}", "voxel_detr_tiny.toml", seed, _with_duplicates(pred, 0.6, seed))
        _run(tmp_path, f"cq_s{seed}", "conquer_tiny.toml", seed, _with_duplicates(pred, 0.05, 10 + seed))
    return tmp_path


def test_runs_differing_in_the_seed_are_one_row(evals):
    records = collect([evals / "evals"])
    groups = seed_groups(records)
    assert len(groups) == 2 * 3  # two models x (top-300, score >= 0.1 with and without NMS)
    assert all([r.seed for r in g] == [0, 1] for g in groups)
    assert {r.label for r in records} == {"voxel_detr_tiny", "conquer_tiny"}
    result = make_report([evals / "evals"], evals / "report", picture=False, resamples=200)
    main = next(t for t in result.tables if t.title.startswith("Main"))
    assert len(main.rows) == 6 and all(row[3] == "2 (0,1)" for row in main.rows)
    sparsity = next(t for t in result.tables if t.title.startswith("Sparsity"))
    dup = sparsity.header.index("duplicate FP/scene")
    assert all("±" in row[dup] for row in sparsity.rows)  # the seeds' duplicates differ


def test_claims_table_says_what_the_data_says(evals):
    result = make_report([evals / "evals"], evals / "report", picture=False, resamples=200)
    claims = result.tables[0]
    assert claims.title.startswith("Claims")
    rows = {r[0]: r for r in claims.rows}
    verdict = claims.header.index("verdict")
    assert rows["ConQueR has fewer duplicate FP/scene"][verdict] == "holds"
    assert rows["ConQueR keeps fewer predictions/scene at score >= 0.1"][verdict] == "holds"
    assert rows["ConQueR has fewer duplicate FP/scene"][claims.header.index("segments")] == str(N_FRAMES // PER_SEGMENT)
    assert "Claims" in (evals / "report" / "tables.md").read_text()
    # Swap the roles: the same data now contradicts the claims.
    for seed in (0, 1):
        for model in ("vd", "cq"):
            (evals / "evals" / f"{model}_s{seed}").rename(evals / "evals" / f"tmp_{model}_s{seed}")
    gt_pred = _gt_and_pred(seed=1)[1]
    for seed in (0, 1):
        _run(evals, f"vd_s{seed}", "voxel_detr_tiny.toml", seed, _with_duplicates(gt_pred, 0.05, 10 + seed))
        _run(evals, f"cq_s{seed}", "conquer_tiny.toml", seed, _with_duplicates(gt_pred, 0.6, seed))
    swapped = make_report([evals / "evals" / f"{m}_s{s}" for m in ("vd", "cq") for s in (0, 1)],
                          evals / "report2", picture=False, resamples=200).tables[0]
    rows = {r[0]: r for r in swapped.rows}
    assert rows["ConQueR has fewer duplicate FP/scene"][verdict] == "does not hold"


def test_runs_trained_for_other_lengths_get_no_verdict(evals):
    """A claim between runs of other step or epoch counts says so instead of a verdict; the
    training table shows each run's steps, epochs and wall time."""
    gt_pred = _gt_and_pred(seed=1)[1]
    vd = {"steps": 1200, "epochs": 15.0, "train_time_s": 744.0, "threads": 1}
    cq = {"steps": 900, "epochs": 11.25, "train_time_s": 750.0, "threads": 1}
    _run(evals, "vd", "voxel_detr_tiny.toml", 0, _with_duplicates(gt_pred, 0.6, 0), vd, root="unequal")
    _run(evals, "cq", "conquer_tiny.toml", 0, _with_duplicates(gt_pred, 0.05, 10), cq, root="unequal")
    result = make_report([evals / "unequal"], evals / "report3", picture=False, resamples=200)
    claims, training = result.tables[0], result.tables[1]
    rows = {r[0]: r for r in claims.rows}
    verdict = claims.header.index("verdict")
    for claim in ("ConQueR >= Voxel-DETR in mAPH/L2", "ConQueR has fewer duplicate FP/scene"):
        assert rows[claim][verdict] == "unequal training (1200 vs 900 steps)"
    # One model with and without NMS: trained alike by definition.
    assert rows["NMS on ped,cyc raises ConQueR's mAPH/L2"][verdict] in ("holds", "does not hold", "undecided")
    assert training.title.startswith("Training")
    cells = {r[0]: r for r in training.rows}
    assert cells["Voxel-DETR"][3:6] == ["1200", "15", "12.4"]
    assert cells["ConQueR"][3:6] == ["900", "11.25", "12.5"]
    # Equal steps but other epochs (another batch size): still unequal.
    vd_same_steps = {**vd, "steps": 900}
    _run(evals, "vd", "voxel_detr_tiny.toml", 0, _with_duplicates(gt_pred, 0.6, 0), vd_same_steps, root="unequal2")
    _run(evals, "cq", "conquer_tiny.toml", 0, _with_duplicates(gt_pred, 0.05, 10), cq, root="unequal2")
    claims = make_report([evals / "unequal2"], evals / "report4", picture=False, resamples=200).tables[0]
    assert {r[0]: r for r in claims.rows}["ConQueR >= Voxel-DETR in mAPH/L2"][verdict] == \
        "unequal training (15 vs 11.25 epochs)"
