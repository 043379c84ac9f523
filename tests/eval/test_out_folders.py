"""Where `conquer eval` writes: by default a folder of its own per checkpoint (or prediction
file) and selection, never one an earlier eval wrote; an --out that holds one is refused unless
--overwrite, which leaves no stale variant folders of the earlier call beside this call's."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from conquer.box_table import write_ground_truth
from conquer.checkpoint import save_checkpoint
from conquer.eval.evaluate import run_eval
from conquer.eval.selection import EvalConfig, Selection
from conquer.models.detector import ConQueR
from conquer.report.collect import collect
from conquer_cli.app import main
from conquer_cli.eval import default_out_dir
from tests.support.stress_frames import ground_truth_table, prediction_table, random_frames

FIDS = [f"seg{i // 10:02d}/{1000 + i}" for i in range(20)]


@pytest.fixture
def files(tmp_path):
    d = random_frames(20, seed=3)
    write_ground_truth(ground_truth_table(d, FIDS), FIDS, tmp_path / "gt.parquet")
    pq.write_table(prediction_table(d, FIDS), tmp_path / "pred.parquet")
    return tmp_path


def _cli(argv: list[str], code: int = 0) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == code


def test_default_out_dir_is_one_folder_per_checkpoint():
    assert default_out_dir(Path("runs/x/checkpoints/best.pt")) == Path("runs/x/eval/best")
    assert default_out_dir(Path("runs/x/checkpoints/last.pt")) == Path("runs/x/eval/last")
    assert default_out_dir(Path("models/step_40.pt")) == Path("eval/step_40")
    assert default_out_dir(None, Path("preds/centerpoint_val.parquet")) == Path("eval/centerpoint_val")


def test_evals_never_change_an_earlier_evals_results(files, monkeypatch, capsys):
    """Three evals of two prediction files into the default output: each its own folder, the
    first ones' metrics.json unchanged; the same eval twice gets a second folder."""
    monkeypatch.chdir(files)
    (files / "other.parquet").write_bytes((files / "pred.parquet").read_bytes())
    gt = ["--ground-truth", str(files / "gt.parquet")]
    _cli(["eval", "--predictions", "pred.parquet", *gt, "--nms", "ped,cyc"])
    first = (files / "eval/pred/score0.1+nms-ped-cyc-score0.1/score0.1/metrics.json").read_bytes()
    _cli(["eval", "--predictions", "pred.parquet", *gt, "--top-n", "300", "--score-threshold", "0"])
    _cli(["eval", "--predictions", "other.parquet", *gt, "--score-threshold", "0.3"])
    _cli(["eval", "--predictions", "pred.parquet", *gt, "--nms", "ped,cyc"])
    found = sorted(str(p.parent.relative_to(files / "eval")) for p in (files / "eval").rglob("metrics.json"))
    assert found == ["other/score0.3/score0.3",
                     "pred/score0.1+nms-ped-cyc-score0.1-2/score0.1",
                     "pred/score0.1+nms-ped-cyc-score0.1-2/score0.1+nms-ped-cyc-score0.1",
                     "pred/score0.1+nms-ped-cyc-score0.1/score0.1",
                     "pred/score0.1+nms-ped-cyc-score0.1/score0.1+nms-ped-cyc-score0.1",
                     "pred/top300/top300"]
    assert (files / "eval/pred/score0.1+nms-ped-cyc-score0.1/score0.1/metrics.json").read_bytes() == first


def test_an_out_folder_with_an_earlier_eval_is_refused_unless_overwrite(files, capsys):
    base = ["eval", "--predictions", str(files / "pred.parquet"), "--ground-truth", str(files / "gt.parquet"),
            "--out", str(files / "e")]
    _cli(base)
    before = (files / "e" / "score0.1" / "metrics.json").read_bytes()
    capsys.readouterr()
    _cli([*base, "--top-n", "5", "--score-threshold", "0"], code=1)
    err = capsys.readouterr().err
    assert "holds an earlier eval (score0.1)" in err and "--overwrite" in err
    assert (files / "e" / "score0.1" / "metrics.json").read_bytes() == before and not (files / "e" / "top5").exists()


def test_a_rerun_removes_the_variants_it_does_not_write(files):
    out = files / "out"
    nms = EvalConfig(Selection(nms_classes=("ped", "cyc")))
    assert list(run_eval(files / "pred.parquet", out, nms, ground_truth=files / "gt.parquet").variants) == [
        "score0.1", "score0.1+nms-ped-cyc-score0.1"]
    # Beside them: a variant folder of an older call holding a file of the user's, a folder eval
    # did not write, and a metrics.json of another variant's name (copied, not eval's for that folder).
    top = EvalConfig(Selection(score_threshold=0.0, top_n=5))
    run_eval(files / "pred.parquet", files / "older", top, ground_truth=files / "gt.parquet")
    (files / "older" / "top5").rename(out / "top5")
    (out / "top5" / "mine.txt").write_text("keep me")
    (out / "notes").mkdir()
    (out / "notes" / "metrics.json").write_text("{}")
    (out / "copy").mkdir()
    (out / "copy" / "metrics.json").write_text((out / "score0.1" / "metrics.json").read_text())
    before = {p.name for p in out.iterdir()}
    assert before == {"score0.1", "score0.1+nms-ped-cyc-score0.1", "top5", "notes", "copy"}

    res = run_eval(files / "pred.parquet", out, EvalConfig(), ground_truth=files / "gt.parquet")
    assert res.removed == ["score0.1+nms-ped-cyc-score0.1", "top5"]
    assert res.notes[-1] == ("removed variant folders of an earlier eval that this one did not write: "
                             "score0.1+nms-ped-cyc-score0.1/, top5/ (other files kept)")
    assert {p.name for p in out.iterdir()} == {"score0.1", "top5", "notes", "copy"}
    assert [p.name for p in (out / "top5").iterdir()] == ["mine.txt"]
    assert (out / "notes" / "metrics.json").read_text() == "{}"
    # The same call again removes nothing.
    assert run_eval(files / "pred.parquet", out, EvalConfig(), ground_truth=files / "gt.parquet").removed == []


def test_the_cli_names_the_removed_folders(files, capsys):
    base = ["eval", "--predictions", str(files / "pred.parquet"), "--ground-truth", str(files / "gt.parquet"),
            "--out", str(files / "e")]
    _cli([*base, "--nms", "ped,cyc"])
    capsys.readouterr()
    _cli([*base, "--overwrite"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("note: removed")]
    assert lines == ["note: removed variant folders of an earlier eval that this one did not write: "
                     "score0.1+nms-ped-cyc-score0.1/"]
    assert sorted(p.parent.name for p in (files / "e").glob("*/metrics.json")) == ["score0.1"]


def test_best_and_last_get_their_own_folders(tiny_cache, tmp_path):
    """eval --checkpoint without --out: runs/X/eval/best/<selection>/ and runs/X/eval/last/<selection>/,
    all in the report."""
    cfg, val = tiny_cache("val")
    torch.manual_seed(0)
    state = {"config": cfg.to_dict(), "model": ConQueR(cfg).eval().state_dict()}
    ckpts = tmp_path / "runs" / "x" / "checkpoints"
    for name, step in (("best", 1), ("last", 2)):
        save_checkpoint(ckpts / f"{name}.pt", {**state, "step": step})
    _cli(["--quiet", "eval", "--checkpoint", str(ckpts / "best.pt"), "--cache", str(val), "--nms", "ped,cyc",
          "--device", "cpu"])
    _cli(["--quiet", "eval", "--checkpoint", str(ckpts / "last.pt"), "--cache", str(val), "--device", "cpu"])
    ev = tmp_path / "runs" / "x" / "eval"
    nms = "score0.1+nms-ped-cyc-score0.1"
    assert sorted(str(p.relative_to(ev)) for p in ev.rglob("*") if p.is_dir()) == [
        "best", f"best/{nms}", f"best/{nms}/score0.1", f"best/{nms}/{nms}", "last", "last/score0.1",
        "last/score0.1/score0.1"]
    for name, step, folder in (("best", 1, nms), ("last", 2, "score0.1")):
        assert (ev / name / folder / "predictions.parquet").is_file()
        meta = json.loads((ev / name / folder / "score0.1" / "metrics.json").read_text())["meta"]
        assert meta["checkpoint"] == str(ckpts / f"{name}.pt") and meta["checkpoint_step"] == step
    records = collect([tmp_path / "runs"])
    assert sorted((r.label, r.variant_label) for r in records) == [
        ("voxel_detr_tiny (x/best.pt)", "score >= 0.1"),
        ("voxel_detr_tiny (x/best.pt)", "score >= 0.1 + NMS ped,cyc at score >= 0.1"),
        ("voxel_detr_tiny (x/last.pt)", "score >= 0.1")]
