"""`run_eval`: selection order, variant folders, outcomes, sparsity, and bad inputs."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from conquer.box_table import BOX_COLUMNS, write_ground_truth
from conquer.errors import ConquerError, DataError
from conquer.eval.evaluate import run_eval
from conquer.eval.selection import EvalConfig, Selection, parse_nms_classes
from tests.support.stress_frames import write_eval_files

FIDS = [f"seg{i // 10:02d}/{1000 + i}" for i in range(60)]


@pytest.fixture
def files(tmp_path):
    pred, gt = write_eval_files(tmp_path, FIDS, seed=5)
    return tmp_path, pred, gt


def test_variants_layout_and_meta(files):
    tmp, pred, _ = files
    res = run_eval(tmp / "pred.parquet", tmp / "out", EvalConfig(Selection(nms_classes=("ped", "cyc"))),
                   ground_truth=tmp / "gt.parquet")
    assert list(res.variants) == ["score0.1", "score0.1+nms-ped-cyc-score0.1"]
    for name in res.variants:
        folder = tmp / "out" / name
        m = json.loads((folder / "metrics.json").read_text())
        assert set(m) == {"LEVEL_1", "LEVEL_2", "range", "sparsity", "meta"}
        for level in ("LEVEL_1", "LEVEL_2"):
            vals = [m[level][c] for c in ("Vehicle", "Pedestrian", "Cyclist")]
            assert all(0 <= v["AP"] <= 1 and 0 <= v["APH"] <= v["AP"] + 1e-6 for v in vals)
            assert m[level]["mAP"] == pytest.approx(np.mean([v["AP"] for v in vals]))
        assert set(m["range"]) == {"[0, 30)", "[30, 50)", "[50, +inf)"}
        assert m["meta"]["variant"] == name and m["meta"]["frames"] == 60
        pr = pq.read_table(folder / "pr.parquet")
        assert set(pr.column_names) == {"class", "level", "score_cutoff", "precision", "precision_heading", "recall"}
        assert pr.num_rows == 3 * 2 * 101
        sel = pq.read_table(folder / "predictions.parquet")
        assert set(sel.column("outcome").to_pylist()) <= {"TP", "FP", "duplicate_FP"}
        assert min(sel.column("score").to_pylist()) >= np.float32(0.1)
        tp = sel.filter(pc.equal(sel.column("outcome"), "TP"))
        assert all(g is not None for g in tp.column("matched_gt_id").to_pylist())
    a, b = (res.variants[k] for k in res.variants)
    # NMS removes pedestrian / cyclist predictions only, duplicates first of all.
    assert b["sparsity"]["predictions"] < a["sparsity"]["predictions"]
    assert b["LEVEL_2"]["Vehicle"] == a["LEVEL_2"]["Vehicle"]
    dup_a, dup_b = (v["sparsity"]["duplicate_false_positives"]["Pedestrian"] for v in (a, b))
    assert dup_b < dup_a
    assert b["sparsity"]["false_positives"]["Vehicle"] == a["sparsity"]["false_positives"]["Vehicle"]


def test_top_n_and_names(files):
    tmp, _, _ = files
    res = run_eval(tmp / "pred.parquet", tmp / "out", EvalConfig(Selection(score_threshold=0.0, top_n=5)),
                   ground_truth=tmp / "gt.parquet")
    m = res.variants["top5"]
    sel = pq.read_table(tmp / "out" / "top5" / "predictions.parquet")
    counts = np.unique(sel.column("frame_id").to_pylist(), return_counts=True)[1]
    assert counts.max() <= 5 and m["sparsity"]["predictions"] == len(sel)
    name = Selection(score_threshold=0.1, nms_classes=("ped",), top_n=300).variant_name()
    assert name == "score0.1+nms-ped-score0.1+top300"
    assert parse_nms_classes("ped,cyc") == ("ped", "cyc") and parse_nms_classes("all") == ("veh", "ped", "cyc")
    assert parse_nms_classes("none") == ()
    with pytest.raises(ConquerError):
        parse_nms_classes("ped,bus")


def test_class_without_gt_is_null(files):
    tmp, pred, gt = files
    gt2 = gt.filter(pc.not_equal(gt.column("label"), 4))
    write_ground_truth(gt2, FIDS, tmp / "gt2.parquet")
    m = run_eval(tmp / "pred.parquet", tmp / "o2", EvalConfig(), ground_truth=tmp / "gt2.parquet").variants["score0.1"]
    assert m["LEVEL_2"]["Cyclist"] is None
    assert m["LEVEL_2"]["mAP"] == pytest.approx((m["LEVEL_2"]["Vehicle"]["AP"] + m["LEVEL_2"]["Pedestrian"]["AP"]) / 2)


def test_bad_inputs(files):
    tmp, pred, gt = files
    gtp = tmp / "gt.parquet"
    cfg = EvalConfig()

    def write(table, name):
        pq.write_table(table, tmp / name)
        return tmp / name

    with pytest.raises(DataError, match="lacks column.*score"):
        run_eval(write(pred.drop(["score"]), "a.parquet"), tmp / "o", cfg, ground_truth=gtp)
    x = pred.column("x").to_numpy().copy()
    x[3] = np.nan
    with pytest.raises(DataError, match="NaN/inf box"):
        run_eval(write(pred.set_column(pred.column_names.index("x"), "x", pa.array(x)), "b.parquet"), tmp / "o", cfg,
                 ground_truth=gtp)
    lab = pred.column("label").to_numpy().copy()
    lab[0] = 7
    with pytest.raises(DataError, match="unknown label 7"):
        run_eval(write(pred.set_column(pred.column_names.index("label"), "label", pa.array(lab)), "c.parquet"),
                 tmp / "o", cfg, ground_truth=gtp)
    fid = pred.column("frame_id").to_pylist()
    fid[0] = "other/1"
    extra = write(pred.set_column(0, "frame_id", pa.array(fid)), "d.parquet")
    with pytest.raises(DataError, match="not in the ground truth.*--allow-extra-frames"):
        run_eval(extra, tmp / "o", cfg, ground_truth=gtp)
    assert run_eval(extra, tmp / "o", cfg, ground_truth=gtp, allow_extra_frames=True).dropped_extra == 1
    (tmp / "empty.parquet").write_bytes(b"")
    with pytest.raises(DataError, match="empty file"):
        run_eval(tmp / "empty.parquet", tmp / "o", cfg, ground_truth=gtp)
    (tmp / "text.parquet").write_text("frame_id,x\n")
    with pytest.raises(DataError, match="not a readable parquet"):
        run_eval(tmp / "text.parquet", tmp / "o", cfg, ground_truth=gtp)
    with pytest.raises(ConquerError, match="not found"):
        run_eval(tmp / "nope.parquet", tmp / "o", cfg, ground_truth=gtp)
    with pytest.raises(ConquerError, match="exactly one"):
        run_eval(tmp / "pred.parquet", tmp / "o", cfg)
    with pytest.raises(DataError, match="lacks column.*num_points"):
        run_eval(tmp / "pred.parquet", tmp / "o", cfg, ground_truth=write(gt.drop(["num_points"]), "g.parquet"))


def test_eval_on_a_prepared_cache(tmp_path, tiny_segments, small_cfg):
    """GT straight from a cache split; perfect predictions give AP 1."""
    from conquer.data.cache import CacheSplit
    from conquer.data.prepare import prepare

    prepare(tiny_segments[0], tmp_path / "cache", "val", small_cfg)
    labels = CacheSplit(tmp_path / "cache" / "val").labels_table()
    pred = pa.table({"frame_id": labels.column("frame_id"), **{c: labels.column(c) for c in BOX_COLUMNS},
                     "score": pa.array(np.full(labels.num_rows, 0.9, np.float32)), "label": labels.column("label")})
    pq.write_table(pred, tmp_path / "p.parquet")
    res = run_eval(tmp_path / "p.parquet", tmp_path / "o", EvalConfig(), cache=tmp_path / "cache" / "val")
    m = res.variants["score0.1"]
    assert m["LEVEL_2"]["mAP"] == pytest.approx(1.0)
    assert m["sparsity"]["false_positives_per_scene"] == 0


def test_variant_names_and_labels_carry_every_nms_setting():
    # Two selections that keep different boxes never share a folder, and the report's row says why.
    top = Selection(score_threshold=0.0, nms_classes=("ped", "cyc"), top_n=300)
    assert top.variant_name() == "nms-ped-cyc-score0.1+top300"
    assert top.nms_label() == "NMS ped,cyc at score >= 0.1"
    other = replace(top, nms_score_threshold=0.2, nms_iou_threshold=0.5, nms_mode="3d")
    assert other.variant_name() == "nms-ped-cyc-score0.2-iou0.5-3d+top300"
    assert other.nms_label() == "NMS ped,cyc at score >= 0.2, IoU 0.5, 3D IoU"
    assert Selection().nms_label() == "" and Selection().variant_name() == "score0.1"


def test_the_range_breakdown_is_each_shard_matched_on_its_own():
    """One matching of the within-shard pairs, counted per shard, gives what matching each shard's boxes
    alone gives, bit for bit (crowds, boxes across the 30 m / 50 m edges included)."""
    from conquer.eval.evaluate import Collected, _ap_block, _range_breakdown, _range_of
    from conquer.eval.loading import Boxes
    from conquer.eval.selection import EvalConfig, Selection
    from tests.support.stress_frames import random_frames

    d = random_frames(150, seed=5)
    pred = Boxes(frame=d["pd_frame"], box=d["pd_box"], label=d["pd_type"].astype(np.int64), score=d["pd_score"])
    gt = Boxes(frame=d["gt_frame"], box=d["gt_box"], label=d["gt_type"].astype(np.int64),
               num_points=d["gt_num_points"], difficulty=d["gt_difficulty"])
    cfg = EvalConfig(Selection(score_threshold=0.0))
    collect = Collected()
    _ap_block(pred, gt, cfg, collect)
    got = _range_breakdown(pred, gt, cfg, collect)
    ps, gs = _range_of(pred.box, cfg.range_edges), _range_of(gt.box, cfg.range_edges)
    alone = [_ap_block(pred.take(ps == s), gt.take(gs == s), cfg) for s in range(3)]
    assert list(got.values()) == alone
    assert all(b["LEVEL_2"]["mAP"] for b in alone)


def test_a_bad_ground_truth_is_the_error_shown_beside_bad_predictions(files):
    """The predictions are read on a thread while the ground truth is: when both are bad, the ground
    truth's error is the one raised, as when they were read one after the other."""
    tmp, pred, _ = files
    (tmp / "bad_gt.parquet").write_bytes(b"PAR1 not a parquet file")
    pq.write_table(pred.drop(["score"]), tmp / "bad_pred.parquet")
    for predictions in (tmp / "pred.parquet", tmp / "bad_pred.parquet"):
        with pytest.raises(DataError, match="not a readable parquet"):
            run_eval(predictions, tmp / "o", EvalConfig(), ground_truth=tmp / "bad_gt.parquet")
    with pytest.raises(DataError, match="lacks column.*score"):
        run_eval(tmp / "bad_pred.parquet", tmp / "o", EvalConfig(), ground_truth=tmp / "gt.parquet")


@pytest.mark.parametrize("which", ["pred", "gt"])
def test_a_damaged_column_page_is_one_line_naming_the_file(files, which):
    """The tables are read a column at a time: a page that fails its checksum, in a column read after the
    file opened well, is still the one-line error naming the file."""
    tmp, pred, gt = files
    table = pred if which == "pred" else gt
    path = tmp / f"damaged_{which}.parquet"
    pq.write_table(table.replace_schema_metadata(table.schema.metadata), path, compression="none",
                   write_page_checksum=True)
    meta = pq.ParquetFile(path).metadata
    column = meta.row_group(0).column(table.schema.get_field_index("heading"))
    data = bytearray(path.read_bytes())
    at = column.data_page_offset + column.total_compressed_size - 5  # inside the page's values
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    pq.ParquetFile(path)  # the footer is whole: the damage is met when the column is read
    args = {"predictions": path, "ground_truth": tmp / "gt.parquet"} if which == "pred" else {
        "predictions": tmp / "pred.parquet", "ground_truth": path}
    with pytest.raises(DataError, match="not a readable parquet file") as err:
        run_eval(args["predictions"], tmp / "o", EvalConfig(), ground_truth=args["ground_truth"])
    assert path.name in str(err.value)
