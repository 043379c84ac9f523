"""Report records: run identity, labels by config difference, NMS twins, the paper column."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conquer.box_table import write_ground_truth
from conquer.config import load_config
from conquer.eval.selection import SCORE_01, SCORE_01_NMS_PED_CYC, TOP_300, Selection
from conquer.report.collect import collect, run_folder
from conquer.report.paper import paper_row
from conquer.report.tables import main_table, nms_pairs
from conquer_cli.app import main
from tests.support.stress_frames import ground_truth_table, prediction_table, random_frames

REPO = Path(__file__).resolve().parents[2]


def _metrics(aph: float, ckpt: str, cfg, nms=(), top_n=0, score=0.1, sha="x"):
    block = {c: {"AP": aph, "APH": aph, "num_gt": 3} for c in ("Vehicle", "Pedestrian", "Cyclist")}
    block["Cyclist"] = None  # a class without GT
    level = {**block, "mAP": aph, "mAPH": aph}
    sparsity = {"frames": 2, "predictions": 4, "predictions_per_scene_mean": 2.0, "predictions_per_scene_median": 2.0,
                "false_positives": {}, "duplicate_false_positives": {}, "false_positives_per_scene": 1.0,
                "duplicate_false_positives_per_scene": 0.5}
    meta = {"checkpoint": ckpt, "checkpoint_step": 5, "config_sha256": sha, "config_name": cfg.name,
            "config": cfg.to_dict(), "selection": {"score_threshold": score, "nms_classes": list(nms), "top_n": top_n}}
    return {"LEVEL_1": level, "LEVEL_2": level, "sparsity": sparsity, "meta": meta}


def _write(root: Path, name: str, metrics: dict) -> None:
    (root / name).mkdir(parents=True)
    (root / name / "metrics.json").write_text(json.dumps(metrics))


def test_two_runs_of_one_config_stay_apart(tmp_path):
    cfg = load_config(REPO / "configs" / "conquer_tiny.toml")
    _write(tmp_path, "a/score0.1", _metrics(0.2, "runs/a/checkpoints/last.pt", cfg))
    _write(tmp_path, "a/score0.1+nms-ped-cyc-score0.1", _metrics(0.3, "runs/a/checkpoints/last.pt", cfg,
                                                                 nms=("ped", "cyc")))
    _write(tmp_path, "b/score0.1", _metrics(0.4, "runs/b/checkpoints/last.pt", cfg))
    _write(tmp_path, "b/score0.1+nms-ped-cyc-score0.1", _metrics(0.1, "runs/b/checkpoints/last.pt", cfg,
                                                                 nms=("ped", "cyc")))
    records = collect([tmp_path])
    assert len({r.run_key for r in records}) == 2
    assert {r.label for r in records} == {"conquer_tiny (a/last.pt)", "conquer_tiny (b/last.pt)"}
    pairs = nms_pairs(records)
    assert len(pairs) == 2 and all(off.run_key == on.run_key for off, on in pairs)
    assert ({(off.metrics["LEVEL_2"]["mAPH"], on.metrics["LEVEL_2"]["mAPH"]) for off, on in pairs}
            == {(0.2, 0.3), (0.4, 0.1)})
    table = main_table(records, paper=True)
    assert all(row[-1] in ("70.3/67.7", "-") for row in table.rows)  # R18 ConQueR, score >= 0.1 without NMS only
    assert sum(row[-1] == "70.3/67.7" for row in table.rows) == 2
    assert any("-" == cell for row in table.rows for cell in row)  # the Cyclist None renders as "-"


def test_labels_name_the_config_difference(tmp_path):
    cfg = load_config(REPO / "configs" / "conquer_tiny.toml")
    tau = load_config(REPO / "configs" / "conquer_tiny.toml", {"model.query_contrast.tau": 0.2})
    _write(tmp_path, "d", _metrics(0.2, "runs/d/checkpoints/last.pt", cfg, sha="d"))
    _write(tmp_path, "t", _metrics(0.2, "runs/t/checkpoints/last.pt", tau, sha="t"))
    _write(tmp_path, "u", _metrics(0.2, "runs/u/checkpoints/last.pt", cfg, sha="d2"))
    labels = sorted(r.label for r in collect([tmp_path]))
    assert labels[-1] == "conquer_tiny [model.query_contrast.tau=0.2]"


def test_paper_rows():
    wide = load_config(REPO / "configs" / "conquer_wide_wod.toml").to_dict()
    assert paper_row("ConQueR", wide, SCORE_01_NMS_PED_CYC)["mAPH"] == 71.6
    assert paper_row("ConQueR", wide, SCORE_01)["mAP"] == 73.1
    assert paper_row("ConQueR", wide, SCORE_01.with_nms(("veh",))) is None
    assert paper_row("Voxel-DETR", {"name": "voxel_detr_wod"}, TOP_300)["mAP"] == 68.8
    assert paper_row("Voxel-DETR", {"name": "voxel_detr_wod"}, SCORE_01) is None
    # The paper's NMS at another IoU is another selection.
    other_iou = dataclasses.replace(SCORE_01_NMS_PED_CYC, nms_iou_threshold=0.5)
    assert paper_row("ConQueR", wide, other_iou) is None


def test_selections_are_matched_by_value_not_by_label():
    """A label can hide a setting (top-300 over a score threshold) or round one; the value does neither."""
    plain = Selection.from_dict({"top_n": 300, "score_threshold": 0.0, "nms_classes": []})
    assert plain == TOP_300 and plain.label() == "top-300"
    over_score = Selection.from_dict({"top_n": 300, "score_threshold": 0.3})
    assert over_score != TOP_300 and over_score.label() == "score >= 0.3, top-300"
    near = Selection.from_dict({"score_threshold": 0.1000001})
    assert near.label() == SCORE_01.label() and near != SCORE_01
    # metrics of older versions without the NMS settings read as the defaults they ran with
    assert Selection.from_dict({"score_threshold": 0.1, "nms_classes": ["ped", "cyc"]}) == SCORE_01_NMS_PED_CYC
    assert SCORE_01_NMS_PED_CYC.without_nms() == SCORE_01
    assert SCORE_01_NMS_PED_CYC.label() == "score >= 0.1 + NMS ped,cyc at score >= 0.1"
    # a range cut is part of the selection (and of its label); metrics without one read as none
    cut = Selection.from_dict({"score_threshold": 0.1, "max_range": 100.5})
    assert cut != SCORE_01 and cut.label() == "score >= 0.1, within 100.5 m"
    assert Selection.from_dict({"score_threshold": 0.1, "max_range": None}) == SCORE_01


def test_predictions_without_a_checkpoint_are_named_by_their_label(tmp_path):
    """Evaluated without a checkpoint (no config): named by --label, else the file's name."""
    fids = [f"seg{i // 10:02d}/{1000 + i}" for i in range(20)]
    d = random_frames(20, seed=4)
    write_ground_truth(ground_truth_table(d, fids), fids, tmp_path / "gt.parquet")
    pq.write_table(prediction_table(d, fids), tmp_path / "centerpoint_val.parquet")
    base = ["--quiet", "eval", "--predictions", str(tmp_path / "centerpoint_val.parquet"),
            "--ground-truth", str(tmp_path / "gt.parquet")]
    for extra in (["--out", str(tmp_path / "ev" / "a")],
                  ["--label", "CenterPoint", "--out", str(tmp_path / "ev" / "b")]):
        with pytest.raises(SystemExit) as exc:
            main([*base, *extra])
        assert exc.value.code == 0
    metas = {p.parent.parent.name: json.loads(p.read_text())["meta"] for p in tmp_path.glob("ev/*/*/metrics.json")}
    assert metas["a"]["label"] == "centerpoint_val" and metas["b"]["label"] == "CenterPoint"
    records = collect([tmp_path / "ev"])
    assert {r.model_label for r in records} == {"centerpoint_val", "CenterPoint"}
    assert {r.label for r in records} == {"centerpoint_val", "CenterPoint"}
    assert all(row[0] != "Voxel-DETR" for row in main_table(records, paper=True).rows)
    # Metrics of older versions without a label: the prediction file's name, still no Voxel-DETR.
    old = json.loads((tmp_path / "ev" / "a" / "score0.1" / "metrics.json").read_text())
    del old["meta"]["label"]
    _write(tmp_path / "old", "x/score0.1", old)
    assert [r.model_label for r in collect([tmp_path / "old"])] == ["centerpoint_val"]


def test_eval_layouts_new_old_and_training_validation(tmp_path):
    """runs/X/eval/<checkpoint>/<variant> (eval's layout), runs/X/eval/<variant> (earlier versions') and
    runs/X/val/<variant> (training's validation, no config) are all read."""
    cfg = load_config(REPO / "configs" / "conquer_tiny.toml")
    runs = tmp_path / "runs"
    _write(runs, "x/eval/best/score0.1", _metrics(0.3, "runs/x/checkpoints/best.pt", cfg))
    _write(runs, "x/eval/last/score0.1", _metrics(0.2, "runs/x/checkpoints/last.pt", cfg))
    _write(runs, "y/eval/score0.1", _metrics(0.4, "runs/y/checkpoints/last.pt", cfg, sha="y"))
    val = _metrics(0.1, "", cfg)
    val["meta"] = {"checkpoint_step": 5, "selection": val["meta"]["selection"]}
    _write(runs, "z/val/score0.1", val)
    _write(runs, "w/eval/best/score0.1", val)
    records = {str(r.path.relative_to(runs)): r for r in collect([runs])}
    assert set(records) == {"x/eval/best/score0.1", "x/eval/last/score0.1", "y/eval/score0.1", "z/val/score0.1",
                            "w/eval/best/score0.1"}
    assert records["x/eval/best/score0.1"].label == "conquer_tiny (x/best.pt)"
    assert records["x/eval/last/score0.1"].label == "conquer_tiny (x/last.pt)"
    assert records["y/eval/score0.1"].label == "conquer_tiny (y/last.pt)"
    # Without a config or label, a record is named by its run folder, whichever the layout.
    assert records["z/val/score0.1"].label == "z" and records["w/eval/best/score0.1"].label == "w"
    assert [run_folder(Path(p)).name for p in ("r/x/eval/best/score0.1", "r/x/eval/score0.1", "r/x/val/top300",
                                                 "r/x/eval/best/top300-2/top300", "r/x/eval_score/top300")] == [
        "x", "x", "x", "x", "x"]


def test_rows_name_the_nms_settings(tmp_path):
    # metrics.json of older versions lack the NMS settings: they ran with the defaults.
    cfg = load_config(REPO / "configs" / "conquer_tiny.toml")
    old = _metrics(0.2, "runs/a/checkpoints/last.pt", cfg, nms=("ped", "cyc"), top_n=300, score=0.0)
    new = _metrics(0.2, "runs/a/checkpoints/last.pt", cfg, nms=("ped",), top_n=300, score=0.0)
    new["meta"]["selection"].update(nms_score_threshold=0.3, nms_iou_threshold=0.5, nms_mode="bev")
    _write(tmp_path, "old/nms-ped-cyc+top300", old)
    _write(tmp_path, "new/nms-ped-score0.3-iou0.5+top300", new)
    labels = {r.path.parent.name: r.variant_label for r in collect([tmp_path])}
    assert labels == {"old": "top-300 + NMS ped,cyc at score >= 0.1",
                      "new": "top-300 + NMS ped at score >= 0.3, IoU 0.5"}
