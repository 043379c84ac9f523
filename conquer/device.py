"""The torch device a command runs on, from its ``--device`` name."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from conquer.errors import ConquerError

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``; under torchrun ``cuda`` is this
    process's GPU (``LOCAL_RANK``). An unknown name, or CUDA without a device, is a ConquerError."""
    import torch  # on use: the CLI reads DEVICES before anything may load torch (see conquer.train.threads)

    if name not in DEVICES:
        raise ConquerError(f"--device must be auto, cpu or cuda, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConquerError("--device cuda: no CUDA device available "
                           "(install a CUDA build of torch; see docs/install.md, GPU install)")
    if name == "cuda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device(name)
