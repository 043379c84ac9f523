"""The official WOD metric op as a backend, run in the reference environment through a subprocess.

``make reference-env`` builds that environment (``.venv-wod``); point
``CONQUER_REFERENCE_PYTHON`` at another interpreter that has waymo-open-dataset.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from conquer.errors import ConquerError

RUNNER = Path(__file__).with_name("official_op_runner.py")
_DEFAULT_PYTHON = Path(__file__).resolve().parents[2] / ".venv-wod" / "bin" / "python"


def reference_python() -> Path:
    """Interpreter of the reference environment, or a clear error on how to build it."""
    path = Path(os.environ.get("CONQUER_REFERENCE_PYTHON", _DEFAULT_PYTHON))
    if not path.exists():
        raise ConquerError(f"--metrics official needs the reference environment, the official waymo-open-dataset "
                           f"package in its own venv; no Python at {path}: build it with `make reference-env` "
                           "(in a checkout: .venv-wod), or point CONQUER_REFERENCE_PYTHON at that venv's python")
    return path


def official_metrics(arrays: dict[str, np.ndarray], with_range: bool = True, repeat: int = 1) -> dict:
    """Run the official op on flat arrays (``pd_box``, ``pd_type``, ``pd_score``, ``pd_frame``,
    ``gt_box``, ``gt_type``, ``gt_frame``, ``gt_level``: effective levels, 0-point GTs removed).

    Returns ``{breakdown name: {"AP", "APH"}, "seconds": op wall time}``.
    """
    python = reference_python()
    with tempfile.TemporaryDirectory() as tmp:
        inp, out = Path(tmp) / "in.npz", Path(tmp) / "out.json"
        np.savez(inp, **arrays)
        cmd = [str(python), str(RUNNER), str(inp), str(out), "--repeat", str(repeat)]
        if not with_range:
            cmd.append("--no-range")
        env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
        env.update(TF_CPP_MIN_LOG_LEVEL="3", CUDA_VISIBLE_DEVICES="")
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
            raise ConquerError(f"official metric op failed ({proc.returncode}): {tail[0]}")
        return json.loads(out.read_text())
