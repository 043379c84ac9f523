"""Fine-tuning with --init: the weights come from the checkpoint, the optimiser and schedule start
afresh, and what did not fit is listed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from conquer.config import load_config, replace_train
from conquer.train.trainer import Trainer, TrainOptions
from conquer_cli.app import main

REPO = Path(__file__).resolve().parents[2]


def _trainer(config: str, split: Path, run_dir: Path, **kw) -> Trainer:
    cfg = replace_train(load_config(REPO / "configs" / f"{config}.toml"), batch_size=2, workers=0)
    return Trainer(cfg, TrainOptions(cache=split, run_dir=run_dir, max_steps=2, threads=1, **kw))


def test_init_takes_the_weights_and_starts_the_schedule_afresh(tiny_cache, tmp_path):
    _, split = tiny_cache("train")
    source = _trainer("voxel_detr_tiny", split, tmp_path / "vd").run().last_checkpoint
    trained = torch.load(source, weights_only=False)["model"]
    tuned = _trainer("voxel_detr_tiny", split, tmp_path / "ft", init=source)
    fresh = _trainer("voxel_detr_tiny", split, tmp_path / "fresh")
    for k, v in tuned.model.state_dict().items():
        assert torch.equal(v, trained[k]), k
    assert any(not torch.equal(v, trained[k]) for k, v in fresh.model.state_dict().items())
    assert tuned.step == 0 and tuned.scheduler.last_epoch == 0 and not tuned.optimizer.state

    # ConQueR from a Voxel-DETR checkpoint: its Query Contrast modules are missing, the EMA decoder
    # starts as a copy of the loaded decoder.
    qc = _trainer("conquer_tiny", split, tmp_path / "qc", init=source)
    ema = {"decoder." + k[len("ema_decoder."):]: v for k, v in qc.model.state_dict().items()
           if k.startswith("ema_decoder.")}
    assert ema and all(torch.equal(v, trained[k]) for k, v in ema.items())


def test_init_through_the_cli_lists_what_it_left_out(tiny_cache, tmp_path, capsys):
    _, split = tiny_cache("train")
    source = _trainer("voxel_detr_tiny", split, tmp_path / "vd").run().last_checkpoint
    argv = ["train", "--config", str(REPO / "configs" / "conquer_tiny.toml"), "--cache", str(split), "--name", "qc",
            "--runs", str(tmp_path), "--max-steps", "1", "--threads", "1", "--workers", "0", "--init", str(source)]
    with pytest.raises(SystemExit) as done:
        main(argv)
    out = capsys.readouterr()
    assert done.value.code == 0, out.err
    assert "initial weights from" in out.out + out.err and "the EMA decoder starts as a copy" in out.out + out.err
    first = [json.loads(line) for line in (tmp_path / "qc" / "metrics.jsonl").read_text().splitlines()]
    init = next(r["init"] for r in first if "init" in r)
    assert init["missing"] and not init["unexpected"]
    assert all(k.startswith(("query_contrast.", "ema_decoder.")) for k in init["missing"])
    with pytest.raises(SystemExit) as refused:
        main(["train", "--name", "qc", "--runs", str(tmp_path), "--resume", "--init", str(source)])
    assert refused.value.code == 2 and "--init starts a new run" in capsys.readouterr().err


def test_a_checkpoint_of_the_former_contrast_layout_is_refused_in_one_line(tmp_path):
    from conquer.checkpoint import load_checkpoint, save_checkpoint
    from conquer.errors import ConquerError

    path = save_checkpoint(tmp_path / "old.pt", {"model": {}, "config": {"model": {"contrast": {"enabled": True}}}})
    with pytest.raises(ConquerError, match="written before model.contrast was split"):
        load_checkpoint(path)
