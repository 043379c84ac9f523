"""`conquer run` with several stages at once ([pipeline] jobs / --jobs): the scheduler on fake
processes (order, dependencies, failures, signals), then real stage processes end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conquer import pipeline
from conquer.pipeline import PipelineError
from conquer.pipeline.parallel import StageInterrupted
from tests.support.pipelines import COMMANDS, load_pipeline

REPO = Path(__file__).resolve().parents[2]

#: Three synth stages and a prepare of a's output (c waits for a).
_FOUR = '''
[pipeline]
name = "four"
jobs = {jobs}
[stage.a]
kind = "synth"
out_dir = "{root}/a"
{small}
[stage.b]
kind = "synth"
out_dir = "{root}/b"
{small}
[stage.c]
kind = "prepare"
src = "@a"
out = "{root}/c"
split = "train"
config = "{tiny}"
[stage.d]
kind = "synth"
out_dir = "{root}/d"
{small}
'''
_SMALL = 'segments = 1\nframes = 1\npreset = "tiny"'


def _four(root: Path, jobs) -> str:
    return _FOUR.format(jobs=jobs, root=root, small=_SMALL, tiny=REPO / "configs" / "voxel_detr_tiny.toml")


def _stamp(root: Path, name: str) -> dict:
    return json.loads((root / name / ("train" if name == "c" else "") / ".conquer-stage.json").read_text())


class FakeProcess:
    """A stage "process" that ends (with ``rc``) after being polled ``polls`` times."""

    def __init__(self, log, name, rc=0, polls=3):
        self.log, self.name, self.rc, self.left = log, name, rc, polls
        self.signals = []
        log.append(("start", name))

    def poll(self):
        self.left -= 1
        if self.left > 0:
            return None
        self.log.append(("end", self.name))
        return self.rc

    def send_signal(self, sig):
        self.signals.append(sig)


def _run(tmp_path, pipeline_jobs, fail=(), on_start=None, **kw):
    path = tmp_path / "p.toml"
    path.write_text(_four(tmp_path, pipeline_jobs))
    events, procs = [], {}

    def start(name, argv, launch):
        procs[name] = FakeProcess(events, name, rc=1 if name in fail else 0)
        if on_start:
            on_start(name, procs)
        return procs[name]

    def in_process(argv):
        raise AssertionError("with jobs > 1 no stage runs in this process")

    result = pipeline.run_pipeline(path, COMMANDS, in_process, log=lambda m: None, start=start, **kw)
    return result, events, procs


def _most_at_once(events) -> int:
    now = most = 0
    for kind, _ in events:
        now += 1 if kind == "start" else -1
        most = max(most, now)
    return most


def test_stages_run_jobs_at_a_time_in_order_after_their_dependencies(tmp_path, monkeypatch):
    monkeypatch.setattr("conquer.pipeline.parallel.POLL_S", 0.0)
    result, events, _ = _run(tmp_path, 2)
    assert dict(result) == {"a": "ran", "b": "ran", "c": "ran", "d": "ran"}
    assert _most_at_once(events) == 2
    starts = [n for k, n in events if k == "start"]
    assert starts[:2] == ["a", "b"]  # in the pipeline's order
    assert events.index(("end", "a")) < events.index(("start", "c"))  # c waited for a
    for name in "abcd":  # each stamped done, as a serial run does
        assert _stamp(tmp_path, name)["status"] == "done"
    # A second run finds every stage up to date and starts nothing.
    again, events, _ = _run(tmp_path, 2)
    assert set(dict(again).values()) == {"skipped"} and not events


def test_jobs_on_the_command_line_win_over_the_pipeline(tmp_path, monkeypatch):
    monkeypatch.setattr("conquer.pipeline.parallel.POLL_S", 0.0)
    _, events, _ = _run(tmp_path, 1, jobs=3)
    assert _most_at_once(events) == 3


def test_a_failed_stage_stops_new_ones_and_the_running_ones_finish(tmp_path, monkeypatch):
    monkeypatch.setattr("conquer.pipeline.parallel.POLL_S", 0.0)
    with pytest.raises(PipelineError, match=r"stage 'a' \(synth\) exited with 1"):
        _run(tmp_path, 2, fail={"a"})
    # b, started beside a, finished and is kept; c (after a) and d never started.
    assert _stamp(tmp_path, "b")["status"] == "done" and _stamp(tmp_path, "a")["status"] == "running"
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_a_signal_reaches_every_running_stage_once_and_stops_the_run(tmp_path, monkeypatch):
    monkeypatch.setattr("conquer.pipeline.parallel.POLL_S", 0.0)

    def on_start(name, procs):
        if name == "b":  # both a and b run: the runner is told to stop
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(StageInterrupted) as exc:
        _run(tmp_path, 2, on_start=on_start)
    assert exc.value.signal == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the runner's handler is gone again
    # Nothing after the signal started: c and d have no output.
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_bad_jobs_are_refused_before_anything_runs(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_four(tmp_path, 0))
    with pytest.raises(PipelineError, match="jobs must be a whole number >= 1"):
        load_pipeline(path)
    path.write_text(_four(tmp_path, '"two"'))
    with pytest.raises(PipelineError, match="jobs must be a whole number >= 1"):
        load_pipeline(path)
    assert not (tmp_path / "a").exists()


_TRAINS = '''
[pipeline]
name = "two_trainings"
jobs = 2
[stage.vd]
kind = "train"
config = "{repo}/configs/voxel_detr_tiny.toml"
cache = "{cache}"
name = "vd"
runs = "{root}/runs"
max_steps = {steps}
threads = 1
workers = 0
[stage.qc]
kind = "train"
config = "{repo}/configs/conquer_tiny.toml"
cache = "{cache}"
name = "qc"
runs = "{root}/runs"
max_steps = {steps}
threads = 1
workers = 0
'''


def _conquer_run(path: Path, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "conquer_cli", "run", str(path), *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_two_trainings_side_by_side_then_sigterm_stops_both_and_a_rerun_resumes(tiny_cache, tmp_path):
    _, cache = tiny_cache("train")
    path = tmp_path / "two.toml"
    path.write_text(_TRAINS.format(repo=REPO, cache=cache, root=tmp_path, steps=200))
    proc = _conquer_run(path)
    lines: list[str] = []
    # Wait until both trainings logged a step, then stop the runner alone.
    for line in proc.stdout:
        lines.append(line)
        if all(any(x.startswith(f"[{n}]") and " step " in x for x in lines) for n in ("vd", "qc")):
            proc.send_signal(signal.SIGTERM)
            break
    out = "".join(lines) + proc.communicate(timeout=120)[0]
    assert proc.returncode == 143, out
    assert "stopped by SIGTERM" in out
    for name in ("vd", "qc"):  # each stage stopped after its step with a checkpoint
        assert (tmp_path / "runs" / name / "checkpoints" / "last.pt").is_file(), out
        assert any(x.startswith(f"[{name}]") and "SIGTERM" in x for x in out.splitlines()), out
    # A re-run resumes both.
    proc = _conquer_run(path, "--dry-run")
    plan = proc.communicate(timeout=120)[0]
    assert plan.count("--resume") == 2, plan


def test_jobs_option_runs_real_stage_processes(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_four(tmp_path, 1))
    t0 = time.perf_counter()
    proc = _conquer_run(path, "--jobs", "2")
    out = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, out
    assert "[a] wrote" in out and "[b] wrote" in out  # each stage's output behind its name
    assert all(_stamp(tmp_path, n)["status"] == "done" for n in "abcd")
    assert time.perf_counter() - t0 < 300


def test_a_runner_failure_stops_its_running_stages(tmp_path, monkeypatch):
    """A stage that cannot start (here: the start itself fails) stops the ones already running."""
    monkeypatch.setattr("conquer.pipeline.parallel.POLL_S", 0.0)
    started = {}

    def on_start(name, procs):
        started[name] = procs[name]
        if name == "b":
            raise OSError("cannot start b")

    with pytest.raises(OSError, match="cannot start b"):
        _run(tmp_path, 2, on_start=on_start)
    assert started["a"].signals == [signal.SIGTERM]
