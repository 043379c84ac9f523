"""A train stage with launch options runs under torch.distributed.run: 2 CPU processes (gloo)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.pipelines import fails_before_running, load_pipeline

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "voxel_detr_tiny.toml"


def _pipeline(root: Path, launch: str) -> str:
    return (f'[stage.raw]\nkind = "synth"\nout_dir = "{root}/raw"\nsegments = 2\nframes = 2\npreset = "tiny"\n'
            'workers = 1\n'
            f'[stage.cache]\nkind = "prepare"\nsrc = "@raw"\nout = "{root}/cache"\nsplit = "train"\n'
            f'config = "{TINY}"\nworkers = 1\n'
            f'[stage.train]\nkind = "train"\nconfig = "{TINY}"\ncache = "@cache"\nname = "ddp"\nruns = "{root}/runs"\n'
            f'max_steps = 2\nbatch_size = 1\nworkers = 0\nthreads = "1"\n{launch}')


def test_launch_options_are_not_command_options(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_pipeline(tmp_path, "nproc_per_node = 2\n"))
    train = next(st for st in load_pipeline(path)[1] if st.name == "train")
    assert train.launch == {"nproc_per_node": 2} and "--nproc-per-node" not in train.argv
    path.write_text(_pipeline(tmp_path, ""))
    single = next(st for st in load_pipeline(path)[1] if st.name == "train")
    assert single.argv == train.argv and single.key != train.key  # the world size is in the key


@pytest.mark.parametrize("launch, message", [
    ("nproc_per_node = 0\n", "nproc_per_node must be a positive integer"),
    ('rdzv_endpoint = "nohost"\n', 'rdzv_endpoint must be "host:port"'),
    ('nnodes = "two"\n', 'nnodes must be a positive integer or "MIN:MAX"'),
])
def test_bad_launch_options_fail_before_anything_runs(tmp_path, monkeypatch, launch, message):
    fails_before_running(tmp_path, _pipeline(tmp_path, launch), message, monkeypatch)


def test_launch_options_only_on_train_stages(tmp_path, monkeypatch):
    text = f'[stage.raw]\nkind = "synth"\nout_dir = "{tmp_path}/raw"\nnproc_per_node = 2\n'
    fails_before_running(tmp_path, text, "has no option 'nproc_per_node'", monkeypatch)


def test_a_train_stage_runs_on_two_processes(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_pipeline(tmp_path, "nproc_per_node = 2\n"))
    cmd = [sys.executable, "-m", "conquer_cli", "run", str(path)]
    plan = subprocess.run([*cmd, "--dry-run"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert "torchrun --nproc-per-node 2 -m conquer_cli train" in plan.stdout, plan.stderr
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "x 2 process(es)" in run.stdout + run.stderr
    assert (tmp_path / "runs" / "ddp" / "checkpoints" / "last.pt").exists()
    again = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert "0 stage(s) ran, 3 up to date" in again.stdout
