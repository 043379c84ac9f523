"""SIGTERM (a cluster's preemption) and Ctrl-C stop training after the step in progress,
with a resumable checkpoint, one line saying so, and exit 143 / 130; --resume then continues
with the losses of an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from conquer.checkpoint import load_checkpoint
from conquer.train.stop_signals import StopSignals, exit_code

REPO = Path(__file__).resolve().parents[2]
TINY = str(REPO / "configs" / "voxel_detr_tiny.toml")
STEPS = 12


def _argv(cache: Path, runs: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "conquer_cli", "train", "--config", TINY, "--cache", str(cache), "--name", "r",
            "--runs", str(runs), "--max-steps", str(STEPS), "--workers", "1", "--threads", "1",
            "--set", "train.log_every=1", "--set", "train.checkpoint_every=100", *extra]


def _losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


def _signalled_run(cache: Path, runs: Path, sig: int) -> tuple[subprocess.CompletedProcess, int]:
    """A training sent ``sig`` (to its whole process group, the loader worker too, as a
    terminal's Ctrl-C or a scheduler's preemption) once its third step is logged."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_argv(cache, runs), cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    metrics, deadline = runs / "r" / "metrics.jsonl", time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if metrics.exists() and max(_losses(runs / "r"), default=0) >= 3:
            break
        time.sleep(0.05)
    sent_after = max(_losses(runs / "r"), default=0)
    os.killpg(proc.pid, sig)
    out, err = proc.communicate(timeout=300)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err), sent_after


@pytest.fixture(scope="module")
def straight_losses(tiny_cache, tmp_path_factory) -> dict[int, float]:
    """The losses of the same training, uninterrupted."""
    _, cache = tiny_cache("train")
    runs = tmp_path_factory.mktemp("straight")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    straight = subprocess.run(_argv(cache, runs), cwd=REPO, env=env, capture_output=True, text=True)
    assert straight.returncode == 0, straight.stderr
    return _losses(runs / "r")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_saves_and_resume_continues_as_if_uninterrupted(sig, straight_losses, tiny_cache, tmp_path):
    _, cache = tiny_cache("train")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc, sent_after = _signalled_run(cache, tmp_path / "cut", sig)
    assert 3 <= sent_after < STEPS, "the run ended before the signal: make it longer"
    assert proc.returncode == exit_code(sig) == {signal.SIGTERM: 143, signal.SIGINT: 130}[sig], proc.stderr
    run = tmp_path / "cut" / "r"
    stopped_at = load_checkpoint(run / "checkpoints" / "last.pt")["step"]
    assert sent_after <= stopped_at < STEPS  # after the step in progress, not at a periodic checkpoint
    line = [x for x in proc.stderr.splitlines() if "stopped by" in x]
    assert line and f"stopped by {signal.Signals(sig).name} at step {stopped_at} of {STEPS}" in line[-1], proc.stderr
    assert "--resume" in line[-1] and "Traceback" not in proc.stderr
    # The run's own options (config, cache, steps, threads) are what --resume takes.
    resumed = subprocess.run([sys.executable, "-m", "conquer_cli", "train", "--name", "r", "--runs",
                              str(tmp_path / "cut"), "--resume"], cwd=REPO, env=env, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert _losses(run) == straight_losses


def test_a_second_ctrl_c_interrupts_at_once():
    with StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.received == signal.SIGINT and stop.requested(torch.device("cpu")) == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def _rank(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        stop = StopSignals()
        first = stop.requested(torch.device("cpu"))
        if rank == 1:
            stop.received = signal.SIGTERM  # as if only rank 1 had been signalled
        second = stop.requested(torch.device("cpu"))
        Path(f"{out}.{rank}").write_text(json.dumps([first, second]))
    finally:
        dist.destroy_process_group()


def test_every_rank_stops_when_any_rank_is_signalled(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.start_processes(_rank, args=(2, port, str(tmp_path / "r")), nprocs=2, join=True, start_method="spawn")
    got = [json.loads((tmp_path / f"r.{k}").read_text()) for k in (0, 1)]
    assert got == [[None, signal.SIGTERM], [None, signal.SIGTERM]]


def _torchrun(cache: Path, runs: Path, port: int, *extra: str) -> list[str]:
    """`conquer train` on two CPU processes (gloo) under torch.distributed.run, as a cluster starts it."""
    return [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(port),
            *_argv(cache, runs, *extra)[1:]]


def test_sigterm_under_torchrun_stops_every_rank_at_one_step_and_resume_continues(tiny_cache, tmp_path):
    """A scheduler's SIGTERM to the whole job (torchrun's agent and both ranks): the ranks finish
    the same step, rank 0 saves, and a resumed two-process run has the uninterrupted one's losses (within
    float noise)."""
    import socket

    def port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    _, cache = tiny_cache("train")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    straight = subprocess.run(_torchrun(cache, tmp_path / "straight", port(), "--workers", "0"), cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=600)
    assert straight.returncode == 0, straight.stderr
    proc = subprocess.Popen(_torchrun(cache, tmp_path / "cut", port(), "--workers", "0"), cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    run, deadline = tmp_path / "cut" / "r", time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (run / "metrics.jsonl").exists() and max(_losses(run), default=0) >= 3:
            break
        time.sleep(0.05)
    sent_after = max(_losses(run), default=0)
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert 3 <= sent_after < STEPS, "the run ended before the signal: make it longer"
    assert proc.returncode != 0  # torchrun's own code for a signalled job
    stopped_at = load_checkpoint(run / "checkpoints" / "last.pt")["step"]
    assert sent_after <= stopped_at < STEPS
    # One line, from rank 0, after both ranks agreed on the step (an all-reduce each step).
    lines = [x for x in err.splitlines() if f"stopped by SIGTERM at step {stopped_at} of {STEPS}" in x]
    assert lines and max(_losses(run)) == stopped_at, err
    resumed = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                              str(port()), "-m", "conquer_cli", "train", "--name", "r", "--runs", str(tmp_path / "cut"),
                              "--resume"], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    # Within float noise, not bit for bit: two gloo ranks' runs matched exactly in most CI runs, but one
    # (2026-12-25, beside another test worker) differed from the step after the stop by 4e-6 relative,
    # growing to 3e-5 by step 12: the tolerance is 3x that. The single-process resumes above stay bit for bit.
    straight = _losses(tmp_path / "straight" / "r")
    assert _losses(run) == pytest.approx(straight, rel=1e-4), f"stopped at step {stopped_at}"
