"""--resume with another --config / --set: refused naming the keys that differ, or with
--allow-config-change taken and recorded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from conquer.config import load_config

REPO = Path(__file__).resolve().parents[2]
TINY = str(REPO / "configs" / "voxel_detr_tiny.toml")


def _train(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "conquer_cli", "train", *args], cwd=REPO, env=env,
                          capture_output=True, text=True)


def test_resume_refuses_a_changed_config_unless_allowed(tiny_cache, tmp_path):
    _, cache = tiny_cache("train")
    run = ["--name", "r", "--runs", str(tmp_path)]
    first = _train("--config", TINY, "--cache", str(cache), *run, "--max-steps", "2", "--workers", "0",
                   "--threads", "1", "--set", "train.log_every=1")
    assert first.returncode == 0, first.stderr
    # The same config as the run's (its --set included) is no change.
    same = _train(*run, "--resume", "--config", TINY, "--set", "train.log_every=1")
    assert same.returncode == 0, same.stderr
    # Another value: refused, naming the key and both values; nothing written.
    before = (tmp_path / "r" / "config.toml").read_text()
    refused = _train(*run, "--resume", "--set", "train.optim.lr=0.002")
    assert refused.returncode == 2
    assert "train.optim.lr: 0.001 -> 0.002" in refused.stderr and "--allow-config-change" in refused.stderr
    assert "Traceback" not in refused.stderr and (tmp_path / "r" / "config.toml").read_text() == before
    # --config without the run's --set differs in that key.
    other = _train(*run, "--resume", "--config", TINY)
    assert other.returncode == 2 and "train.log_every: 1 -> " in other.stderr
    # Allowed: trained on with the new value, recorded in config.toml and metrics.jsonl.
    allowed = _train(*run, "--resume", "--set", "train.log_every=1", "--set", "train.optim.lr=0.002",
                     "--allow-config-change")
    assert allowed.returncode == 0, allowed.stderr
    assert load_config(tmp_path / "r" / "config.toml").train.optim.lr == 0.002
    rows = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["config_change"] for r in rows if "config_change" in r] == [{"train.optim.lr": [0.001, 0.002]}]
    assert "changed config (train.optim.lr: 0.001 -> 0.002)" in (tmp_path / "r" / "train.log").read_text()


def test_the_trainer_from_python_refuses_what_the_cli_refuses(tiny_cache, tmp_path):
    """The resume rules live in the library: a Trainer built in Python with another config, step cap
    or training split than its run's is refused as `conquer train --resume` refuses them."""
    import dataclasses

    import pytest

    from conquer.config import replace_train
    from conquer.train.resume import ResumeRefused
    from conquer.train.trainer import Trainer, TrainOptions

    cfg = replace_train(load_config(TINY), workers=0)
    _, cache = tiny_cache("train")
    _, val = tiny_cache("val")
    opts = TrainOptions(cache=cache, run_dir=tmp_path / "r", max_steps=2, device="cpu", threads=1)
    Trainer(cfg, opts).run()
    resume = dataclasses.replace(opts, resume=True)
    other = replace_train(cfg, optim=dataclasses.replace(cfg.train.optim, lr=0.002))
    with pytest.raises(ResumeRefused, match=r"train.optim.lr: 0.001 -> 0.002.*--allow-config-change"):
        Trainer(other, resume)
    with pytest.raises(ResumeRefused, match="was started without --val"):
        Trainer(cfg, dataclasses.replace(resume, val=val))
    with pytest.raises(ResumeRefused, match="was started with --cache"):
        Trainer(cfg, dataclasses.replace(resume, cache=val))
    # Allowed, the changed config trains on (and is recorded, as from the CLI).
    assert Trainer(other, dataclasses.replace(resume, allow_config_change=True)).step == 0
