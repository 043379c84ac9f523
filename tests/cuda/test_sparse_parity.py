"""Every sparse backend that serves CUDA here (spconv's CUDA build, spconv-triton) against the golden
spconv CPU outputs (``tests/golden/sparse_layers.npz``, see ``tests/support/sparse_golden.py``),
fp32 and AMP. The backbone runs under the process's backend (``CONQUER_SPARSE_BACKEND``;
``benchmarks/gpu_check.sh`` runs this file once per installed backend).

Tolerances, as ``max |got - golden| / max |golden|``: fp32 1e-4 a layer and 1e-3 the backbone
(another summation order, and TF32 is off in both packages by default); AMP (fp16 products,
fp32 accumulation) 2e-2 a layer and 5e-2 the backbone.
"""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from tests.cuda.conftest import DEVICE_NAME
from tests.support import sparse_golden as sg

pytestmark = pytest.mark.cuda
DEVICE = torch.device(DEVICE_NAME)
TOLERANCE = {(False, "layer"): 1e-4, (False, "backbone"): 1e-3, (True, "layer"): 2e-2, (True, "backbone"): 5e-2}


def _serving_backends() -> list[str]:
    from conquer.errors import ConquerError
    from conquer.ops.sparse_backend import BACKENDS, select_backend

    names = []
    for name in BACKENDS:
        try:
            if select_backend(name).serves(DEVICE):
                names.append(name)
        except (ConquerError, ImportError):  # not installed, or not importable here: nothing to compare
            continue
    return names


BACKENDS = _serving_backends()


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    with np.load(sg.GOLDEN) as data:
        return {k: data[k] for k in data.files}


def test_some_backend_serves_this_device():
    assert BACKENDS, f"no sparse backend serves {DEVICE}: install spconv-cu12x or spconv-triton"


@pytest.mark.parametrize("amp", [False, True], ids=["fp32", "amp"])
@pytest.mark.parametrize("case", sg.LAYERS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_layers_match_the_golden_outputs(golden, backend, case, amp):
    if amp and DEVICE.type != "cuda":
        pytest.skip("AMP (fp16 autocast) is a CUDA path")
    api = importlib.import_module(backend.replace("-", "_") + ".pytorch")
    got = sg.run_layer(api, case, DEVICE, amp=amp)
    for name, value in got.items():
        err = sg.relative_error(value, golden[f"{case}/{name}"])
        print(f"parity {backend} {case} {name} {'amp' if amp else 'fp32'}: {err:.2e}")
        assert err <= TOLERANCE[(amp, "layer")], (name, err)


@pytest.mark.parametrize("amp", [False, True], ids=["fp32", "amp"])
def test_the_tiny_backbone_matches_the_golden_outputs(golden, amp):
    from conquer.ops.sparse_backend import BACKEND

    if amp and DEVICE.type != "cuda":
        pytest.skip("AMP (fp16 autocast) is a CUDA path")
    got = sg.run_backbone(DEVICE, amp=amp)
    for name, value in got.items():
        err = sg.relative_error(value, golden[f"backbone/{name}"])
        print(f"parity {BACKEND.name} backbone {name} {'amp' if amp else 'fp32'}: {err:.2e}")
        assert err <= TOLERANCE[(amp, "backbone")], (name, err)
