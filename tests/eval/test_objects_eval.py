"""`conquer eval` on WOD Objects files and WOD segments: every way of giving the same predictions and
ground truth gives the same metrics; what the metric cannot score is refused naming the object."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conquer.box_table import write_ground_truth
from conquer.data.cache import CacheSplit
from conquer.errors import DataError
from conquer.eval.evaluate import run_eval
from conquer.eval.export import export_wod_bin
from conquer.eval.selection import EvalConfig, Selection
from conquer.eval.wod_metrics import official_levels
from tests.support.objects_files import write_objects
from tests.wod.test_v2_reader import write_v2

CFG = EvalConfig(Selection(score_threshold=0.0))
NAME = CFG.selection.variant_name()  # "all": no threshold, no NMS, no top-N
CFG_NMS = EvalConfig(Selection(score_threshold=0.0, nms_classes=("ped", "cyc")))


@pytest.fixture(scope="module")
def inputs(tiny_cache, tiny_segments, tmp_path_factory) -> dict[str, Path]:
    """The tiny segments' ground truth as a cache split, a parquet, an Objects file, the v1 folder and a
    v2 root; predictions (the GT boxes jittered, plus false positives) as a parquet and its export."""
    _, split = tiny_cache("val")
    base = tmp_path_factory.mktemp("objects_eval")
    cache = CacheSplit(split)
    gt = cache.labels_table()
    write_ground_truth(gt, list(cache.frame_ids), base / "gt.parquet")
    write_objects(gt, base / "gt.bin", ground_truth=True)
    write_v2(tiny_segments, base / "v2")
    rng = np.random.default_rng(3)
    kept = gt.filter(pa.array(np.isin(gt.column("label").to_numpy(), [1, 2, 4])))
    n = kept.num_rows
    pred = {c: kept.column(c).to_numpy().astype(np.float64) for c in ("x", "y", "z", "length", "width", "height",
                                                                        "heading")}
    for c in ("x", "y"):
        pred[c] = pred[c] + rng.normal(0, 0.15, n)
    table = pa.table({"frame_id": kept.column("frame_id"), **pred,
                      "score": rng.random(n).astype(np.float32), "label": kept.column("label")})
    fp = table.slice(0, n // 2).set_column(1, "x", pa.array(pred["x"][: n // 2] + 7.0))
    table = pa.concat_tables([table, fp.cast(table.schema)])
    pq.write_table(table, base / "pred.parquet")
    export_wod_bin(base / "pred.parquet", base / "pred.bin")
    return {"cache": split, "gt.parquet": base / "gt.parquet", "gt.bin": base / "gt.bin",
            "v1": tiny_segments[0].parent, "v2": base / "v2", "pred.parquet": base / "pred.parquet",
            "pred.bin": base / "pred.bin", "base": base}


def _metrics(out: Path) -> dict:
    """Every variant's metrics.json, less what names the inputs."""
    got = {}
    for f in sorted(out.glob("*/metrics.json")):
        m = json.loads(f.read_text())
        for key in ("predictions", "predictions_sha256", "ground_truth"):
            m["meta"].pop(key)
        got[f.parent.name] = m
    return got


@pytest.mark.parametrize("cfg", [CFG, CFG_NMS], ids=["plain", "nms"])
def test_exported_predictions_score_as_the_parquet(inputs, tmp_path, cfg):
    run_eval(inputs["pred.parquet"], tmp_path / "a", cfg, cache=inputs["cache"])
    run_eval(inputs["pred.bin"], tmp_path / "b", cfg, cache=inputs["cache"])
    a, b = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert a == b
    assert len(a) == (2 if cfg.selection.nms_classes else 1)
    main = next(iter(a.values()))
    assert 0.2 < main["LEVEL_2"]["mAP"] < 0.99 and main["sparsity"]["predictions"] > 0
    name = cfg.selection.variant_name()
    assert pq.read_table(tmp_path / "a" / name / "predictions.parquet").equals(
        pq.read_table(tmp_path / "b" / name / "predictions.parquet"))


@pytest.mark.parametrize("truth", ["gt.parquet", "gt.bin", "v1", "v2"])
def test_every_ground_truth_source_scores_as_the_cache(inputs, tmp_path, truth):
    run_eval(inputs["pred.bin"], tmp_path / "cache", CFG, cache=inputs["cache"])
    run_eval(inputs["pred.bin"], tmp_path / "other", CFG, ground_truth=inputs[truth])
    a, b = _metrics(tmp_path / "cache"), _metrics(tmp_path / "other")
    if truth == "gt.bin":  # an Objects file cannot list frames without objects
        frames_with_objects = len(set(pq.read_table(inputs["gt.parquet"]).column("frame_id").to_pylist()))
        assert b[NAME]["meta"]["frames"] >= frames_with_objects
        for m in (a, b):
            m[NAME]["meta"].pop("frames")
            m[NAME].pop("sparsity")
    assert a == b


def test_shards_given_apart_or_as_a_folder_are_one_set(inputs, tmp_path):
    table = pq.read_table(inputs["pred.parquet"])
    half = table.num_rows // 2
    shards = tmp_path / "shards"
    shards.mkdir()
    for k, part in enumerate((table.slice(0, half), table.slice(half))):
        pq.write_table(part, tmp_path / f"p{k}.parquet")
        export_wod_bin(tmp_path / f"p{k}.parquet", shards / f"part{k}.bin")
    run_eval(inputs["pred.bin"], tmp_path / "one", CFG, cache=inputs["cache"])
    run_eval([shards / "part0.bin", shards / "part1.bin"], tmp_path / "two", CFG, cache=inputs["cache"])
    run_eval(shards, tmp_path / "folder", CFG, cache=inputs["cache"])
    assert _metrics(tmp_path / "one") == _metrics(tmp_path / "two") == _metrics(tmp_path / "folder")


def _objects(tmp_path: Path, rows: list[dict], name: str = "p.bin", ground_truth: bool = False) -> Path:
    base = {"frame_id": "seg/1", "x": 1.0, "y": 2.0, "z": 0.5, "length": 4.0, "width": 2.0, "height": 1.5,
            "heading": 0.1, "label": 1, "score": 0.5, "num_points": 10, "difficulty": 0, "id": "a"}
    return write_objects(pa.Table.from_pylist([{**base, **r} for r in rows]), tmp_path / name, ground_truth)


@pytest.mark.parametrize("row, message", [
    ({"score": 1.5}, r"1 object\(s\) with a score outside \[0, 1\] \(first: object 1 \(context 'seg', timestamp 1\) "
                     r"score 1.5\)"),
    ({"label": 0}, r"of a type the detection metric does not score \(first: object 1 .* type 0 \(TYPE_UNKNOWN\)\)"),
    ({"x": float("nan")}, "with a NaN/inf box value"),
])
def test_what_the_metric_cannot_score_is_refused_naming_the_object(inputs, tmp_path, row, message):
    preds = _objects(tmp_path, [{}, row])
    with pytest.raises(DataError, match=message):
        run_eval(preds, tmp_path / "o", CFG, ground_truth=_objects(tmp_path, [{}], "gt.bin", True))


def test_predicted_signs_are_dropped_and_other_frames_handled_as_the_official_tool(tmp_path):
    gt = _objects(tmp_path, [{}, {"label": 3}], "gt.bin", ground_truth=True)
    preds = _objects(tmp_path, [{}, {"label": 3}, {"frame_id": "seg/2", "score": 0.2}])
    result = run_eval(preds, tmp_path / "o", CFG, ground_truth=gt)
    assert result.notes == ["dropped 1 predicted sign(s): the metric here scores vehicles, pedestrians and cyclists"]
    m = result.variants[NAME]
    # A frame of the predictions only is a frame (its prediction a false positive), as the official tool has it.
    assert m["meta"]["frames"] == 2 and m["sparsity"]["predictions"] == 2
    assert m["sparsity"]["false_positives"]["Vehicle"] == 1
    assert m["LEVEL_1"]["Vehicle"]["AP"] == pytest.approx(1.0)
    # A ground truth that lists its frames (a parquet) refuses predictions of others, as for parquet predictions.
    gt_table = pa.table({"frame_id": ["seg/1"], "x": [1.0], "y": [2.0], "z": [0.5], "length": [4.0], "width": [2.0],
                         "height": [1.5], "heading": [0.1], "label": [1], "num_points": [10], "difficulty": [0]})
    write_ground_truth(gt_table, ["seg/1"], tmp_path / "gt.parquet")
    with pytest.raises(DataError, match="1 prediction\\(s\\) of frames not in the ground truth.*seg/2"):
        run_eval(preds, tmp_path / "p", CFG, ground_truth=tmp_path / "gt.parquet")


def test_ground_truth_levels_and_empty_boxes_follow_the_official_tool(tmp_path):
    # A LEVEL_1 label keeps its level with few points (compute_detection_metrics_main.cc); unset: by points.
    np.testing.assert_array_equal(official_levels(np.array([0, 0, 1, 2, 1]), np.array([5, 6, 3, 100, 100])),
                                  [2, 1, 1, 2, 1])
    gt = _objects(tmp_path, [{}, {"x": 20.0, "num_points": 0}, {"x": 40.0, "num_points": -1}], "gt.bin", True)
    preds = _objects(tmp_path, [{}])
    m = run_eval(preds, tmp_path / "o", CFG, ground_truth=gt).variants[NAME]
    assert m["meta"]["ground_truth_boxes"]["excluded_zero_points"] == 2
    assert m["LEVEL_1"]["Vehicle"]["AP"] == pytest.approx(1.0)


def test_damaged_and_mixed_inputs_are_clear_errors(inputs, tmp_path):
    data = inputs["pred.bin"].read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[:-5])
    with pytest.raises(DataError, match="not a well-formed WOD Objects file: byte .* truncated"):
        run_eval(tmp_path / "cut.bin", tmp_path / "o", CFG, cache=inputs["cache"])
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(DataError, match="empty file"):
        run_eval(tmp_path / "empty.bin", tmp_path / "o", CFG, cache=inputs["cache"])
    from conquer.errors import ConquerError

    with pytest.raises(ConquerError, match="give one parquet prediction file, or WOD Objects"):
        run_eval([inputs["pred.parquet"], inputs["pred.bin"]], tmp_path / "o", CFG, cache=inputs["cache"])
    (tmp_path / "none").mkdir()
    with pytest.raises(ConquerError, match="no .bin files in the predictions folder"):
        run_eval(tmp_path / "none", tmp_path / "o", CFG, cache=inputs["cache"])


def test_frame_codes_of_a_dictionary_column_are_those_of_its_strings():
    """Parquet frame ids read as dictionaries (several chunks, each its own dictionary, nulls and unknown
    frames among them) code as the plain strings do; an open list takes unknown frames in alike."""
    import pyarrow as pa

    from conquer.eval.objects_input import FrameList

    col = pa.chunked_array([pa.array(["s/2", None, "s/9", "s/1"]).dictionary_encode(),
                            pa.array(["s/3", "s/3", "s/9"]).dictionary_encode(),
                            pa.array([], pa.string()).dictionary_encode(),
                            pa.array([None, None], pa.string()).dictionary_encode()])
    plain = col.cast(pa.string())
    assert FrameList(["s/1", "s/2", "s/3"]).codes(col).tolist() == [1, -1, -1, 0, 2, 2, -1, -1, -1]
    assert FrameList(["s/1", "s/2", "s/3"]).codes(plain).tolist() == [1, -1, -1, 0, 2, 2, -1, -1, -1]
    a, b = FrameList(["s/1"], open=True), FrameList(["s/1"], open=True)
    assert a.codes(col).tolist() == b.codes(plain).tolist() and a.ids == b.ids
