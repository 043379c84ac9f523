"""The sparse-convolution backend switch: which package serves, what it refuses, and that a
checkpoint's parameter layout is the same under spconv and spconv-triton."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conquer.ops import sparse_backend
from conquer.ops.sparse_backend import BACKEND_ENV, SparseBackendError, SpconvMissingError, select_backend

REPO = Path(__file__).resolve().parents[2]


def test_the_default_backend_on_this_cpu_machine_is_spconv():
    assert sparse_backend.BACKEND.name == "spconv" and sparse_backend.BACKEND.cpu
    assert sparse_backend.spconv is importlib.import_module("spconv.pytorch")
    sparse_backend.BACKEND.check_device("cpu")  # serves: no error


def test_auto_picks_spconv_triton_for_a_gpu_when_spconv_is_its_cpu_build():
    cpu_only = select_backend("spconv")
    assert not cpu_only.cuda  # the `cpu` extra's build, as installed here
    assert select_backend("auto", cuda_visible=True).name == "spconv-triton"
    assert select_backend("auto", cuda_visible=False).name == "spconv"


def test_spconv_triton_refuses_the_cpu_in_one_line():
    triton = select_backend("spconv-triton")
    assert triton.cuda and not triton.cpu and triton.serves("cuda") and not triton.serves("cpu")
    with pytest.raises(SparseBackendError) as err:
        triton.check_device(torch.device("cpu"))
    msg = str(err.value)
    assert "\n" not in msg and "spconv-triton runs on CUDA / ROCm GPUs only" in msg and f"{BACKEND_ENV}=spconv" in msg


def test_spconv_cpu_build_refuses_cuda_in_one_line():
    with pytest.raises(SparseBackendError) as err:
        select_backend("spconv").check_device("cuda")
    assert "CPU-only build" in str(err.value) and "'.[triton]'" in str(err.value) and "\n" not in str(err.value)


def test_an_unknown_setting_is_one_line(monkeypatch):
    monkeypatch.setenv(BACKEND_ENV, "spconv3")
    with pytest.raises(SparseBackendError, match="expected auto, spconv or spconv-triton"):
        select_backend()


def test_a_backend_asked_for_but_missing_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "spconv_triton", None)  # as if the `triton` extra were not installed
    monkeypatch.setitem(sys.modules, "spconv_triton.pytorch", None)
    with pytest.raises(SpconvMissingError, match=r"spconv-triton is not installed: pip install -e '\.\[triton\]'"):
        select_backend("spconv-triton")
    monkeypatch.setitem(sys.modules, "spconv", None)
    monkeypatch.setitem(sys.modules, "spconv.pytorch", None)
    with pytest.raises(SpconvMissingError) as err:
        select_backend("spconv")
    assert str(err.value) == (f"{BACKEND_ENV}=spconv but spconv is not installed: pip install -e '.[cpu]' (CPU) or "
                              "'.[cu126]' (CUDA 12.6); see docs/install.md, GPU install")


def _run(code: str, backend: str) -> subprocess.CompletedProcess:
    env = {**os.environ, BACKEND_ENV: backend, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def test_train_with_spconv_triton_on_the_cpu_stops_with_one_line(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    code = (f"from conquer_cli.app import main\nmain(['train', '--config', 'voxel_detr_tiny', '--cache', "
            f"{str(cache)!r}, '--name', 'x', '--runs', {str(tmp_path / 'runs')!r}, '--max-steps', '1', "
            f"'--device', 'cpu'])\n")
    run = _run(code, "spconv-triton")
    assert run.returncode == 1, run.stderr
    assert run.stderr.strip().startswith("error: the sparse backend spconv-triton runs on CUDA / ROCm GPUs only")
    assert "\n" not in run.stderr.strip() and not (tmp_path / "runs").exists()


_STATE = """
import json, sys
from conquer.config import load_config
from conquer.models.detector import ConQueR
from conquer.ops.sparse_backend import BACKEND
model = ConQueR(load_config('configs/{config}.toml'))
print(json.dumps([BACKEND.name, {{k: list(v.shape) for k, v in model.state_dict().items()}}]))
"""


@pytest.mark.parametrize("config", ["voxel_detr_tiny", "conquer_wod"])
def test_checkpoints_have_one_layout_under_both_backends(config):
    """A model built under spconv-triton (built on the CPU: only its compute needs a GPU) has the
    state-dict keys and shapes of one built under spconv, so a checkpoint loads under either."""
    import json

    layouts = {}
    for backend in ("spconv", "spconv-triton"):
        run = _run(_STATE.format(config=config), backend)
        assert run.returncode == 0, run.stderr
        name, layouts[backend] = json.loads(run.stdout.strip().splitlines()[-1])
        assert name == backend
    assert layouts["spconv"] == layouts["spconv-triton"]
    convs = {k: v for k, v in layouts["spconv"].items() if k.startswith("backbone.") and len(v) == 5}
    assert convs and all(len(v) == 5 for v in convs.values())  # [out, kz, ky, kx, in] (spconv 2's KRSC)
    stem = next(v for k, v in convs.items() if k.startswith("backbone.stem."))
    assert stem[-1] == 5 and stem[1:4] == [3, 3, 3]  # in = the 5 voxel features
