"""conquer train: run folder, exact resume, non-finite losses, bad inputs, predict / eval --checkpoint."""

from __future__ import annotations

import dataclasses
import json
import sys

if sys.version_info >= (3, 11):  # tomli is the same parser for Python 3.10
    import tomllib
else:
    import tomli as tomllib
from pathlib import Path

import pytest
import torch

from conquer.checkpoint import load_checkpoint
from conquer.config import config_from_dict, load_config, replace_train
from conquer.errors import ConquerError
from conquer.train.resume import ResumeRefused
from conquer.train.trainer import Trainer, TrainingError, TrainOptions
from conquer_cli.app import main
from tests.support.train_runs import read_records, run_trainer

REPO = Path(__file__).resolve().parents[2]


def test_run_folder_contents(tiny_cfg, caches, tmp_path):
    result = run_trainer(tiny_cfg, caches, tmp_path / "r", max_steps=3, val=caches[1])
    run = tmp_path / "r"
    cfg_back = config_from_dict(tomllib.loads((run / "config.toml").read_text()))
    assert cfg_back == tiny_cfg
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3]
    assert all(r["frames_per_s"] > 0 and r["lr"] > 0 and "dec2/giou" in r for r in steps)
    assert any("val" in r for r in records)
    # Validation writes val/ (eval --checkpoint writes eval/, so neither overwrites the other).
    assert (run / "val" / "score0.1" / "metrics.json").exists() and (run / "val" / "predictions.parquet").exists()
    assert not (run / "eval").exists() and not (run / "val" / "parts").exists()
    state = load_checkpoint(result.last_checkpoint)
    assert state["step"] == 3 and result.best_checkpoint is not None
    assert not list(run.rglob(".*.tmp"))
    with pytest.raises(ConquerError, match="already holds a run"):
        run_trainer(tiny_cfg, caches, run, max_steps=3)


@pytest.mark.parametrize("config", ["voxel_detr_tiny", "conquer_tiny"])
def test_resume_reaches_the_same_weights(config, tiny_cfg, caches, tmp_path):
    # ConQueR adds the EMA decoder (in the model's state) and the noise of its GT groups
    # (torch's RNG, in the checkpoint) to what a resume must restore.
    tiny_cfg = replace_train(load_config(REPO / "configs" / f"{config}.toml"), **{
        f.name: getattr(tiny_cfg.train, f.name) for f in dataclasses.fields(tiny_cfg.train)})
    k = 4  # checkpoint_every = 2 and 9 frames / batch 2 = 4 steps per epoch: crosses an epoch
    straight = Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "a", max_steps=2 * k))
    straight.run()

    class Interrupt(Exception):
        pass

    def stop_after_k(info):
        if info.step == k + 1:  # after step k+1 was logged, but its checkpoint was not written
            raise Interrupt

    first = Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=2 * k),
                    on_step=stop_after_k)
    with pytest.raises(Interrupt):
        first.run()
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == k
    resumed = Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=2 * k, resume=True))
    resumed.run()
    logged = [r["step"] for r in read_records(tmp_path / "b") if "loss" in r]
    assert logged == list(range(1, 2 * k + 1))  # no step logged twice across the interruption
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    diff = max((a[n].double() - b[n].double()).abs().max().item() for n in a)
    assert diff == 0.0
    if config == "conquer_tiny":  # the EMA decoder is in the compared state, and it moved
        ema = [n for n in a if n.startswith("ema_decoder.")]
        assert ema and any((a[n] != a[n.replace("ema_decoder.", "decoder.")]).any() for n in ema)
    # ... and the optimiser state and schedule too.
    assert straight.scheduler.state_dict()["last_epoch"] == resumed.scheduler.state_dict()["last_epoch"] == 2 * k
    # From Python the trainer refuses what conquer train --resume refuses: here another step cap.
    with pytest.raises(ResumeRefused, match="was started with --max-steps 8"):
        Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=5, resume=True))
    (tmp_path / "b" / "run.json").unlink()  # a run of an older version: the checkpoint's plan still refuses it
    with pytest.raises(TrainingError, match="planned 8 steps"):
        Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=5, resume=True)).run()


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tiny_cfg, caches, tmp_path, monkeypatch):
    trainer = Trainer(replace_train(tiny_cfg, checkpoint_every=1),
                      TrainOptions(cache=caches[0], run_dir=tmp_path / "n", max_steps=6))
    real = trainer.criterion.__call__
    calls = {"n": 0}

    def poisoned(outputs, targets, num_boxes):
        calls["n"] += 1
        result = real(outputs, targets, num_boxes)
        if calls["n"] == 3:
            result.terms = {**result.terms, "dec1/giou": torch.tensor(float("nan"))}
            result.total = result.total + result.terms["dec1/giou"]
        return result

    monkeypatch.setattr(trainer, "criterion", poisoned)
    with pytest.raises(TrainingError, match=r"at step 3 in dec1/giou.*last good checkpoint"):
        trainer.run()
    assert load_checkpoint(tmp_path / "n" / "checkpoints" / "last.pt")["step"] == 2


def test_bad_inputs_fail_before_any_work(tiny_cfg, caches, tmp_path, capsys):
    # A valid voxel config (the range a whole number of voxels), but not the cache's.
    other = dataclasses.replace(tiny_cfg, voxel=dataclasses.replace(tiny_cfg.voxel, voxel_size=(0.32, 0.32, 0.2)))
    with pytest.raises(ConquerError, match="voxel config"):
        Trainer(other, TrainOptions(cache=caches[0], run_dir=tmp_path / "x", max_steps=1))
    assert not (tmp_path / "x").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "configs" / "voxel_detr_tiny.toml").read_text()
                   .replace("[train.optim]\n", "[train.optim]\nlearning_rate = 1\n"))
    for argv, message in [
        (["train", "--config", str(bad), "--cache", str(caches[0]), "--name", "x", "--runs", str(tmp_path)],
         "unknown config key"),
        (["train", "--name", "nope", "--runs", str(tmp_path), "--resume", "--cache", str(caches[0])],
         "not a run folder"),
        (["predict", "--checkpoint", str(tmp_path / "missing.pt"), "--cache", str(caches[1]),
          "--out", str(tmp_path / "p.parquet")],
         "checkpoint not found"),
    ]:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 1
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    wrong_type = tmp_path / "wrong.toml"
    wrong_type.write_text((REPO / "configs" / "voxel_detr_tiny.toml").read_text()
                          .replace("batch_size = 2", 'batch_size = "two"'))
    with pytest.raises(SystemExit):
        main(["train", "--config", str(wrong_type), "--cache", str(caches[0]), "--name", "y", "--runs", str(tmp_path)])
    assert "train.batch_size" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def _cli(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0


def test_cli_train_predict_and_eval_checkpoint(caches, tmp_path, capsys):
    runs = tmp_path / "runs"
    _cli(["--quiet", "train", "--config", str(REPO / "configs" / "voxel_detr_tiny.toml"), "--cache", str(caches[0]),
          "--name", "smoke", "--runs", str(runs), "--max-steps", "2", "--workers", "0", "--time-budget", "5",
          "--threads", "2"])
    ckpt = runs / "smoke" / "checkpoints" / "last.pt"
    assert ckpt.exists()
    # Two steps are too few to time: the plan keeps them (and says so).
    records = read_records(runs / "smoke")
    assert [r["plan"]["total_steps"] for r in records if "plan" in r] == [2]
    assert [(r["threads"]["intra_op"], r["threads"]["source"]) for r in records if "threads" in r] == [(2, "--threads")]
    assert load_checkpoint(ckpt)["plan"]["budget_s"] == 300.0
    _cli(["--quiet", "predict", "--checkpoint", str(ckpt), "--cache", str(caches[1]),
          "--out", str(tmp_path / "p.parquet")])
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "p.parquet")
    assert table.column_names == ["frame_id", "x", "y", "z", "length", "width", "height", "heading", "score", "label"]
    assert table.num_rows == 9 * 300
    _cli(["--quiet", "eval", "--checkpoint", str(ckpt), "--cache", str(caches[1]), "--nms", "ped,cyc"])
    # eval --checkpoint X.pt writes runs/NAME/eval/X/<selection>/
    out = runs / "smoke" / "eval" / "last" / "score0.1+nms-ped-cyc-score0.1"
    meta = json.loads((out / "score0.1+nms-ped-cyc-score0.1" / "metrics.json").read_text())["meta"]
    assert meta["checkpoint"] == str(ckpt) and meta["checkpoint_step"] == 2 and meta["config_sha256"]
    assert (out / "score0.1" / "metrics.json").exists()


def test_tensorboard_option(tiny_cfg, caches, tmp_path):
    try:
        import torch.utils.tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ConquerError, match="pip install tensorboard"):
            Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "tb", max_steps=1, tensorboard=True))
        assert not (tmp_path / "tb").exists()
        return
    run_trainer(tiny_cfg, caches, tmp_path / "tb", max_steps=2, tensorboard=True)
    assert list((tmp_path / "tb" / "tensorboard").glob("events.out.tfevents.*"))
