"""`conquer -q run` silences every stage it runs; third-party warnings a user can do nothing
about stay off the console (--debug shows them); a batch log's lines carry their time."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PIPELINE = """
[stage.raw]
kind = "synth"
out_dir = "raw"
segments = 1
frames = 2
preset = "tiny"

[stage.cache]
kind = "prepare"
src = "@raw"
out = "cache"
split = "train"
config = "{config}"

[stage.train]
kind = "train"
config = "{config}"
cache = "@cache"
name = "r"
runs = "runs"
max_steps = 1
workers = 0

[stage.eval]
kind = "eval"
checkpoint = "@train/checkpoints/last.pt"
cache = "@cache"
out = "eval"
"""


def _run(tmp_path: Path, *flags: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "conquer_cli", *flags, "run", "p.toml", "--force"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=600)


def test_quiet_silences_every_stage_and_third_party_warnings_stay_off(tmp_path):
    (tmp_path / "p.toml").write_text(PIPELINE.format(config=REPO / "configs" / "voxel_detr_tiny.toml"))
    quiet = _run(tmp_path, "-q")
    assert quiet.returncode == 0, quiet.stderr
    assert (quiet.stdout, quiet.stderr) == ("", "")
    loud = _run(tmp_path)
    assert loud.returncode == 0, loud.stderr
    assert "[run ] train (train)" in loud.stdout and "LEVEL_2" in loud.stdout
    assert "non-tuple sequence" not in loud.stderr and "is_fx_tracing" not in loud.stderr
    # The training's log lines on a non-terminal stderr carry their time.
    step = [line for line in loud.stderr.splitlines() if " step 1/1 " in line]
    assert step and re.match(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d step 1/1 ", step[0]), loud.stderr
    debug = _run(tmp_path, "--debug")
    assert debug.returncode == 0 and debug.stderr.count("non-tuple sequence") == 1, debug.stderr  # listed once
