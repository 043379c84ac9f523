"""The CUDA paths: run where a GPU is present (``benchmarks/gpu_check.sh``), skipped elsewhere.

``CONQUER_CUDA_TESTS_DEVICE=cpu`` runs the same tests with the CPU in the GPU's place: a
check of the tests themselves on a machine without a GPU (CPU against CPU, AMP off).
"""

from __future__ import annotations

import os

import pytest
import torch

DEVICE_NAME = os.environ.get("CONQUER_CUDA_TESTS_DEVICE", "cuda")


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "cuda: needs a CUDA device (benchmarks/gpu_check.sh runs them)")


def pytest_collection_modifyitems(config, items) -> None:
    if DEVICE_NAME != "cuda" or torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="no CUDA device: run benchmarks/gpu_check.sh on a GPU machine")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)
