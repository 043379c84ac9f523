"""Checkpoints: atomic saves (temp file + rename) and loads with clear errors."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from conquer.errors import ConquerError
from conquer.files import atomic_path

FORMAT = "conquer-checkpoint-1"


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` (plus the format tag) to ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, **state}, tmp)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint; a missing, truncated or foreign file is a :class:`ConquerError`."""
    path = Path(path)
    if path.is_dir():
        raise ConquerError(f"checkpoint {path} is a folder; give a .pt file (e.g. {path}/checkpoints/last.pt)")
    if not path.exists():
        raise ConquerError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError) as exc:
        raise ConquerError(f"checkpoint {path} is unreadable (truncated or not a torch file): "
                           f"{exc.__class__.__name__}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ConquerError(f"{path} is not a conquer checkpoint")
    if "contrast" in ((state.get("config") or {}).get("model") or {}):
        # Its config names model.contrast and its weights contrast.*: both were renamed.
        raise ConquerError(f"{path} was written before model.contrast was split into model.noised_gts / denoising / "
                           "query_contrast / ema: this version cannot read it (retrain, or use the version that "
                           "wrote it)")
    return state
