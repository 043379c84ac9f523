"""conquer train off a terminal (a batch job): step lines on stderr and in train.log, --quiet, and a resume that
takes its options from the run's run.json."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TINY = str(REPO / "configs" / "voxel_detr_tiny.toml")
STEP = re.compile(r"^step (\d+)/(\d+)  epoch 0  loss [\d.]+  lr [\d.e+-]+  [\d.]+ frames/s  ETA (--|\d+:\d\d:\d\d)"
                  r"(  heading APH/AP( \w+ [\d.]+)+)?$")


def conquer(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    # stderr is a pipe, not a terminal: what a SLURM job's log gets.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "conquer_cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env=env)


def _train(cache: Path, runs: Path, *extra: str) -> subprocess.CompletedProcess:
    return conquer("train", "--config", TINY, "--cache", str(cache), "--name", "t", "--runs", str(runs),
                   "--workers", "0", "--threads", "1", "--set", "train.log_every=1", *extra)


def _steps(text: str) -> list[int]:
    """The steps of the step lines in ``text`` (train.log's timestamps dropped)."""
    lines = (re.sub(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d ", "", line) for line in text.splitlines())
    return [int(m.group(1)) for m in map(STEP.match, lines) if m]


def test_step_lines_on_stderr_and_in_train_log(tiny_cache, tmp_path):
    _, cache = tiny_cache("train")
    proc = _train(cache, tmp_path, "--max-steps", "2")
    assert proc.returncode == 0, proc.stderr
    assert _steps(proc.stderr) == [1, 2]
    assert "threads: 1 torch thread(s)" in proc.stderr  # the trainer's events too
    log = (tmp_path / "t" / "train.log").read_text()
    assert _steps(log) == [1, 2] and "threads: 1 torch thread(s)" in log


def test_quiet_after_the_command_silences_the_console_not_train_log(tiny_cache, tmp_path):
    _, cache = tiny_cache("train")
    proc = _train(cache, tmp_path, "--max-steps", "2", "-q")
    assert proc.returncode == 0, proc.stderr
    assert _steps(proc.stderr) == [] and "threads:" not in proc.stderr and proc.stdout == ""
    assert _steps((tmp_path / "t" / "train.log").read_text()) == [1, 2]


def test_resume_takes_the_runs_options(tiny_cache, tmp_path):
    _, cache = tiny_cache("train")
    runs = tmp_path / "runs"
    proc = _train(cache, runs, "--max-steps", "3", "--time-limit", "0")  # stops after the first step
    assert proc.returncode == 0 and "time limit reached at step 1 of 3" in proc.stderr, proc.stderr
    record = json.loads((runs / "t" / "run.json").read_text())
    assert record["cache"] == str(cache.resolve()) and record["max_steps"] == 3 and record["threads"] == 1
    # Another value of a recorded option is refused before any work.
    proc = conquer("train", "--name", "t", "--runs", str(runs), "--resume", "--max-steps", "4")
    assert proc.returncode == 2 and "was started with --max-steps 3" in proc.stderr
    assert "Traceback" not in proc.stderr
    # `conquer train --name NAME --resume`, from another folder: the cache, the step count, the threads
    # come from run.json; the time limit is the one option that may change.
    proc = conquer("train", "--name", "t", "--runs", "runs", "--resume", "--time-limit", "60", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "resumed at step 1 of 3" in proc.stderr and "--threads" in proc.stderr and "done: 3 steps" in proc.stdout
    assert _steps((runs / "t" / "train.log").read_text()) == [1, 2, 3]  # appended
