"""Checkpoints: atomic saves (temp file + rename) and loads with clear errors."""

from __future__ import annotations

import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch

from conquer.errors import ConquerError, first_line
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
                                   f"{first_line(exc)}; is the disk full?): "
                                   f"{kept}") from None
    return path


def newest_intact(folder: Path, first: str = "last.pt") -> tuple[Path, dict[str, Any], str | None]:
    """The checkpoint to resume from in a run's ``checkpoints/`` folder: ``first`` when it reads,
    else the readable one of the highest step among ``step_<N>.pt`` and ``best.pt`` (best.pt's
    BatchNorm statistics are its validated copy's; at equal steps a ``step_<N>.pt``, the training
    state itself, wins). Returns (path, state, why ``first`` was passed over or None); raises
    ``first``'s own error when none reads. Reads one other checkpoint at a time (the newest
    ``step_<N>.pt`` first, by its name), keeping only the best state found."""
    try:
        return folder / first, load_checkpoint(folder / first), None
    except ConquerError as exc:
        error = exc
    steps = sorted(folder.glob("step_*.pt"), key=lambda p: _step_in_name(p), reverse=True)
    found = next(((p, s) for p, s in ((p, _readable(p)) for p in steps) if s is not None), None)
    best = folder / "best.pt"
    best_state = _readable(best) if best.exists() and best.name != first else None
    if best_state is not None and (found is None or int(best_state.get("step") or 0) > int(found[1].get("step") or 0)):
        found = (best, best_state)
    if found is None:
        raise error
    return found[0], found[1], str(error)


def _step_in_name(path: Path) -> int:
    """N of ``step_<N>.pt`` (-1 for another name)."""
    tail = path.stem.removeprefix("step_")
    return int(tail) if tail.isdigit() else -1


def _readable(path: Path) -> dict[str, Any] | None:
    """The checkpoint's state, None when it does not read."""
    try:
        return load_checkpoint(path)
    except ConquerError:
        return None


def training_facts(state: dict[str, Any]) -> dict[str, Any]:
    """How a checkpoint's model was trained, for comparing runs: steps, epochs (None for a
    checkpoint that does not record its steps per epoch), training wall time, threads, ranks."""
    step, spe = state.get("step"), state.get("steps_per_epoch")
    return {"steps": step, "epochs": round(step / spe, 3) if step is not None and spe else None,
            "train_time_s": state.get("train_time_s"), "threads": state.get("threads"),
            "world_size": state.get("world_size")}


def eval_meta(checkpoint: str | Path, state: dict[str, Any], config) -> dict[str, Any]:
    """What an eval of a checkpoint's predictions records of it (metrics.json ``meta``): the
    checkpoint, its step and training facts, and the whole config (``conquer report`` names runs
    by how their configs differ)."""
    return {"checkpoint": str(checkpoint), "checkpoint_step": state.get("step"), "training": training_facts(state),
            "config_sha256": config.digest(), "config_name": config.name, "config": config.to_dict()}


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
    if isinstance(state.get("model"), dict):
        state["model"] = upgrade_model_state(state["model"])
    return state


#: Parameter-name prefixes of earlier versions -> today's (the decoder's parts became one module).
RENAMED_PREFIXES = (("decoder_layers.", "decoder.layers."), ("query_pos.", "decoder.box_embed."),
                    ("heads.", "decoder.heads."), ("ema_decoder.decoder_layers.", "ema_decoder.layers."),
                    ("ema_decoder.query_pos.", "ema_decoder.box_embed."))


def upgrade_model_state(model_state: dict[str, Any]) -> dict[str, Any]:
    """A model state dict with the parameter names of earlier versions renamed to today's (same tensors, same order)."""
    def rename(key: str) -> str:
        for old, new in RENAMED_PREFIXES:
            if key.startswith(old):
                return new + key[len(old):]
        return key

    if not any(k.startswith(old) for k in model_state for old, _ in RENAMED_PREFIXES):
        return model_state
    out = OrderedDict((rename(k), v) for k, v in model_state.items())
    meta = getattr(model_state, "_metadata", None)
    if meta is not None:  # module versions, keyed by module prefix (no trailing dot)
        out._metadata = OrderedDict((rename(k + ".")[:-1] if k else k, v) for k, v in meta.items())
    return out
