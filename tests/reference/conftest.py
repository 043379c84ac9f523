"""The reference environment (.venv-wod, official waymo-open-dataset + TensorFlow).

Conformance tests run the official code in that environment through a subprocess.
It is built by ``make reference-env`` (``make test`` does it). Without it these tests
fail with that instruction; set CONQUER_NO_REFERENCE=1 to skip them explicitly.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
REFERENCE_PYTHON = Path(os.environ.get("CONQUER_REFERENCE_PYTHON", REPO / ".venv-wod" / "bin" / "python"))


@pytest.fixture(scope="session")
def reference_python() -> Path:
    if not REFERENCE_PYTHON.exists():
        if os.environ.get("CONQUER_NO_REFERENCE") == "1":
            pytest.skip("reference environment disabled by CONQUER_NO_REFERENCE=1")
        pytest.fail(f"reference environment missing ({REFERENCE_PYTHON}): run `make reference-env`")
    return REFERENCE_PYTHON


def run_reference(python: Path, script: str, *args: str, timeout: int = 600) -> None:
    """Run a script of tests/reference/ in the reference environment; fail with its stderr."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["TF_CPP_MIN_LOG_LEVEL"] = "3"
    env["CUDA_VISIBLE_DEVICES"] = ""
    proc = subprocess.run(
        [str(python), str(REPO / "tests" / "reference" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    if proc.returncode != 0:
        pytest.fail(f"{script} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
