"""Frame identifiers: ``<segment name>/<timestamp_micros>``, shared by cache, labels, predictions, metrics."""

from __future__ import annotations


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
