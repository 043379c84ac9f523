"""The stamp a finished (or running) stage leaves in its output folder."""

from __future__ import annotations

import json
from pathlib import Path

from conquer.files import write_json_atomic

STAMP = ".conquer-stage.json"


def read_stamp(output: Path) -> dict | None:
    """The stage record in ``output``, or None (no stamp, or unreadable)."""
    try:
        return json.loads((output / STAMP).read_text())
    except (OSError, ValueError):  # ValueError: bad JSON or bytes that are not UTF-8
        return None


def write_stamp(output: Path, record: dict) -> None:
    """Write the stage record into ``output`` (created if missing), atomically."""
    write_json_atomic(output / STAMP, record)
