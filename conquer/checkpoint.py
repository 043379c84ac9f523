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


class CheckpointWriteError(ConquerError):
    """A checkpoint could not be written (full disk, no permission); the previous one is intact."""


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` (plus the format tag) to ``path`` atomically; a failed write (a full disk,
    no permission) is a :class:`CheckpointWriteError` and leaves any earlier ``path`` as it was."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            torch.save({"format": FORMAT, **state}, tmp)
    except (OSError, RuntimeError) as exc:
        # torch's zip writer reports a short write (ENOSPC) as a RuntimeError ("unexpected pos").
        kept = f"the previous {path.name} is intact" if path.exists() else "nothing was written"
        raise CheckpointWriteError(f"could not write checkpoint {path} ({type(exc).__name__}: "
                                   f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}; is the disk full?): "
                                   f"{kept}") from None
    return path


def newest_intact(folder: Path, first: str = "last.pt") -> tuple[Path, dict[str, Any], str | None]:
    """The checkpoint to resume from in a run's ``checkpoints/`` folder: ``first`` when it reads,
    else the readable one of the highest step among ``step_<N>.pt`` and ``best.pt`` (best.pt's
    BatchNorm statistics are its validated copy's). Returns (path, state, why ``first`` was passed
    over or None); raises ``first``'s own error when none reads."""
    try:
        return folder / first, load_checkpoint(folder / first), None
    except ConquerError as exc:
        error = exc
    others = [p for p in folder.glob("*.pt") if p.name != first and not p.name.startswith(".")]
    intact = []
    for p in others:
        try:
            intact.append((p, load_checkpoint(p)))
        except ConquerError:
            continue
    if not intact:
        raise error
    # The newest step; at equal steps a step_<N>.pt (the training state itself) before best.pt.
    path, state = max(intact, key=lambda ps: (int(ps[1].get("step") or 0), ps[0].name != "best.pt"))
    return path, state, str(error)


def _check_crcs(path: Path) -> None:
    """torch.save writes a zip whose every record carries a CRC32, which torch.load does not
    check: a flipped byte inside a tensor would load as another weight. zipfile checks them
    (one read of the file, ~1 GB/s)."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ConquerError(f"checkpoint {path} is unreadable (truncated or not a torch file): "
                           f"{exc.__class__.__name__}") from None
    if bad is not None:
        raise ConquerError(f"checkpoint {path} is damaged: its record {bad.split('/', 1)[-1]} fails its CRC32 "
                           "(bit rot or a bad copy); use another checkpoint of the run") from None


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint; a missing, truncated or foreign file is a :class:`ConquerError`."""
    path = Path(path)
    if path.is_dir():
        raise ConquerError(f"checkpoint {path} is a folder; give a .pt file (e.g. {path}/checkpoints/last.pt)")
    if not path.exists():
        raise ConquerError(f"checkpoint not found: {path}")
    _check_crcs(path)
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
