"""spconv on the CPU reproduces the golden sparse-layer outputs (``tests/golden/sparse_layers.npz``),
which the CUDA parity tests hold every GPU backend to; and the fixture is what its cases compute."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conquer.ops.sparse_backend import BACKEND, spconv
from tests.support import sparse_golden as sg

#: spconv CPU against its own recorded outputs: the same code on another CPU / thread count
#: sums in another order, so not bit for bit.
CPU_TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    with np.load(sg.GOLDEN) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("case", sg.LAYERS)
def test_each_layer_kind_reproduces_its_golden_outputs(golden, case):
    got = sg.run_layer(spconv, case, torch.device("cpu"))
    assert set(got) == {k.split("/", 1)[1] for k in golden if k.startswith(case + "/")}
    for name, value in got.items():
        want = golden[f"{case}/{name}"]
        assert value.shape == want.shape, name
        assert sg.relative_error(value, want) <= CPU_TOLERANCE, (case, name, sg.relative_error(value, want))
    assert np.abs(got["out"]).max() > 0 and np.abs(got["grad_features"]).max() > 0


def test_the_tiny_backbone_reproduces_its_golden_outputs(golden):
    got = sg.run_backbone(torch.device("cpu"))
    assert {f"backbone/{k}" for k in got} == {k for k in golden if k.startswith("backbone/")}
    for name, value in got.items():
        err = sg.relative_error(value, golden[f"backbone/{name}"])
        assert err <= 1e-4, (name, err)  # ~20 layers deep
    assert any(k.startswith("out_") and np.count_nonzero(v) > 1000 for k, v in got.items())


def test_the_golden_file_was_written_by_spconv_and_the_check_can_fail(golden):
    assert BACKEND.name == "spconv" and str(golden["spconv_version"]).startswith("2.3")
    # A one-voxel shift of the input is far outside the tolerance: the comparison sees the data.
    inputs = sg.layer_inputs("subm")
    moved = dict(inputs, sites=inputs["sites"] + np.array([0, 0, 0, 1], np.int32) * (inputs["sites"][:, 3:] < 23))
    x = spconv.SparseConvTensor(torch.from_numpy(moved["features"]), torch.from_numpy(moved["sites"]),
                                list(sg.LAYER_GRID), sg.LAYER_BATCH)
    assert sg.relative_error(x.dense().numpy(), golden["dense/out"]) > 0.5
