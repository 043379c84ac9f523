"""benchmarks/gpu_check.sh on a machine without a GPU: each step says in one line why it failed, and
the steps after a failure still run."""

from __future__ import annotations

import subprocess
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def _check(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "benchmarks/gpu_check.sh", *args, str(tmp_path / "logs")], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_without_a_gpu_each_step_fails_in_one_line_and_the_next_still_runs(tmp_path):
    assert not torch.cuda.is_available()
    run = _check(tmp_path, "--only", "env,nccl", "--budget", "200")
    lines = run.stdout.strip().splitlines()
    assert run.returncode == 1, run.stdout + run.stderr
    assert [line.split(":")[0] for line in lines] == ["gpu-check env", "gpu-check nccl", "gpu-check"]
    assert lines[0].startswith("gpu-check env: FAILED (exit 1: torch ") and "torch sees no CUDA device" in lines[0]
    assert "sparse backend spconv 2.3" in lines[0]
    assert lines[1].startswith("gpu-check nccl: FAILED (exit 1: ")
    assert lines[2].startswith("gpu-check: 2 step(s) failed (env nccl) in ")
    assert (tmp_path / "logs" / "env.log").exists() and (tmp_path / "logs" / "nccl.log").exists()


def test_a_spent_budget_skips_the_rest_with_a_line_each(tmp_path):
    run = _check(tmp_path, "--only", "env,inference", "--budget", "0")
    assert run.returncode == 1
    assert run.stdout.splitlines()[:2] == ["gpu-check env: FAILED (not run: the 0 s budget is spent)",
                                          "gpu-check inference: FAILED (not run: the 0 s budget is spent)"]
