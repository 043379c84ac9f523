"""Eval refuses a selection that needs pairs a `conquer predict` file left out, and records what it held."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from conquer.box_table import write_ground_truth
from conquer.errors import DataError
from conquer.eval.evaluate import run_eval
from conquer.eval.selection import EvalConfig, Selection
from conquer_cli.app import main
from tests.support.stress_frames import ground_truth_table, prediction_table, random_frames

FIDS = [f"seg{i // 10:02d}/{1000 + i}" for i in range(20)]
# The file's record of what `conquer predict` kept (the format itself is under test).
PREDICT_META = b"conquer.predict"


def _record(top_n: int, score_floor: float, pairs_per_frame: int) -> bytes:
    return json.dumps({"top_n": top_n, "score_floor": score_floor, "pairs_per_frame": pairs_per_frame}).encode()


SOURCE = _record(5, 0.3, 50)


@pytest.fixture
def files(tmp_path):
    d = random_frames(20, seed=3)
    write_ground_truth(ground_truth_table(d, FIDS, with_ids=False), FIDS, tmp_path / "gt.parquet")
    pred = prediction_table(d, FIDS)
    pq.write_table(pred, tmp_path / "plain.parquet")
    pq.write_table(pred.replace_schema_metadata({PREDICT_META: SOURCE}), tmp_path / "pred.parquet")
    return tmp_path


@pytest.mark.parametrize("cfg, message", [
    (EvalConfig(Selection(score_threshold=0.2)), "score threshold 0.2 below the file's floor 0.3"),
    (EvalConfig(Selection(score_threshold=0.0, top_n=6)), "--top-n 6 above the file's 5"),
    # The no-NMS twin (always written) needs every pair above 0.0, though NMS's score covers all classes.
    (EvalConfig(Selection(score_threshold=0.0, nms_classes=("veh", "ped", "cyc"), nms_score_threshold=0.3)),
     "below the file's floor"),
    # NMS's score covers only the NMS classes: vehicles would need every pair above 0.1.
    (EvalConfig(Selection(score_threshold=0.1, nms_classes=("ped", "cyc"), nms_score_threshold=0.5)),
     "below the file's floor"),
])
def test_refuses_selections_the_file_cannot_serve(files, cfg, message):
    with pytest.raises(DataError, match=message):
        run_eval(files / "pred.parquet", files / "out", cfg, ground_truth=files / "gt.parquet")
    assert not (files / "out").exists()  # refused before any work
    # The same table without the record (any other detector's file) is taken as it is.
    run_eval(files / "plain.parquet", files / "out2", cfg, ground_truth=files / "gt.parquet")


@pytest.mark.parametrize("cfg", [
    EvalConfig(Selection(score_threshold=0.3)),  # every pair >= the floor is in the file
    EvalConfig(Selection(score_threshold=0.5, top_n=50)),  # a top-N above N is exact above the floor
    EvalConfig(Selection(score_threshold=0.0, top_n=5)),  # the file's top N
    EvalConfig(Selection(score_threshold=0.3, nms_classes=("ped", "cyc"))),
])
def test_serves_what_it_holds_and_records_it(files, cfg):
    res = run_eval(files / "pred.parquet", files / "out", cfg, ground_truth=files / "gt.parquet")
    for name in res.variants:
        meta = json.loads((files / "out" / name / "metrics.json").read_text())["meta"]
        assert meta["prediction_source"] == {"top_n": 5, "score_floor": 0.3, "pairs_per_frame": 50}


def test_file_holding_every_pair_serves_any_selection(files):
    table = pq.read_table(files / "plain.parquet")
    pq.write_table(table.replace_schema_metadata({PREDICT_META: _record(50, 0.3, 50)}), files / "all.parquet")
    res = run_eval(files / "all.parquet", files / "out", EvalConfig(Selection(score_threshold=0.0)),
                   ground_truth=files / "gt.parquet")
    assert res.variants["all"]["meta"]["prediction_source"]["pairs_per_frame"] == 50


def test_nms_top_n_below_the_floor_notes_short_frames(files):
    # Top-40 after NMS with scores down to 0: where NMS leaves fewer than 40, pairs the file
    # left out could have filled the frame; eval says so instead of refusing.
    cfg = EvalConfig(Selection(score_threshold=0.0, nms_classes=("veh", "ped", "cyc"), nms_score_threshold=0.0,
                               top_n=40))
    table = pq.read_table(files / "plain.parquet")
    pq.write_table(table.replace_schema_metadata({PREDICT_META: _record(40, 0.0, 10_000)}), files / "p.parquet")
    res = run_eval(files / "p.parquet", files / "out", cfg, ground_truth=files / "gt.parquet")
    assert not res.notes  # the floor 0 covers it
    pq.write_table(table.replace_schema_metadata({PREDICT_META: _record(40, 0.3, 10_000)}), files / "p.parquet")
    res = run_eval(files / "p.parquet", files / "out", cfg, ground_truth=files / "gt.parquet")
    short = res.variants["nms-veh-ped-cyc-score0+top40"]["meta"]["selection"]["frames_maybe_short_of_top_n"]
    assert short > 0 and len(res.notes) == 1 and f"in {short} frame(s)" in res.notes[0]
    assert res.variants["top40"]["meta"]["selection"]["frames_maybe_short_of_top_n"] == 0


def test_cli_refusal_is_one_line(files, capsys):
    argv = ["eval", "--predictions", str(files / "pred.parquet"), "--ground-truth", str(files / "gt.parquet"),
            "--score-threshold", "0.05", "--out", str(files / "ev")]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "below the file's floor 0.3" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_malformed_record_is_a_data_error(files):
    table = pq.read_table(files / "plain.parquet")
    pq.write_table(table.replace_schema_metadata({PREDICT_META: b"{not json"}), files / "bad.parquet")
    with pytest.raises(DataError, match="malformed conquer.predict metadata"):
        run_eval(files / "bad.parquet", files / "out", EvalConfig(), ground_truth=files / "gt.parquet")
