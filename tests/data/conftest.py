"""The data tests' shared fixture: a copy of the tiny train split that a test may damage."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture
def split(tiny_cache, tmp_path) -> Path:
    """A copy of the session's tiny train split (with its GT database), the test's own."""
    _, train = tiny_cache("train")
    copy = tmp_path / "cache" / "train"
    shutil.copytree(train, copy)
    return copy
