"""Frame identifiers: ``<segment name>/<timestamp_micros>``, shared by cache, labels, predictions, metrics."""

from __future__ import annotations

import hashlib

import numpy as np


def make_frame_id(segment: str, timestamp_micros: int) -> str:
    """Build the frame id of one frame of a segment."""
    if "/" in segment:
        raise ValueError(f"segment name must not contain '/': {segment!r}")
    return f"{segment}/{int(timestamp_micros)}"


def split_frame_id(frame_id: str) -> tuple[str, int]:
    """Inverse of :func:`make_frame_id`: ``(segment, timestamp_micros)``."""
    segment, sep, ts = frame_id.rpartition("/")
    if not sep or not segment or not ts.lstrip("-").isdigit():
        raise ValueError(f"not a frame id (expected '<segment>/<timestamp_micros>'): {frame_id!r}")
    return segment, int(ts)


def frame_rng(frame_id: str) -> np.random.Generator:
    """A generator seeded by the frame id alone: the same draws for a frame in any run, order or worker."""
    return np.random.default_rng(int.from_bytes(hashlib.sha256(frame_id.encode()).digest()[:8], "little"))
