"""Waymo Open Dataset (v1 Frame protos in TFRecords) I/O without TensorFlow.

Public API:

- :func:`frame_points` -- a serialized Frame -> float32 ``(N, 5)`` points
  ``x, y, z, intensity, elongation`` in the vehicle frame, all lidars.
- :func:`frame_labels` -- a serialized Frame -> dict of label arrays.
- :func:`decode_frame` -- both, plus per-point NLZ flag, lidar and return index.
- :func:`read_records` / :class:`RecordWriter` -- TFRecord framing with CRC checks.
"""

from conquer.wod.frame import FrameData, decode_frame, frame_labels, frame_points
from conquer.wod.tfrecord import RecordWriter, read_records

__all__ = ["FrameData", "decode_frame", "frame_labels", "frame_points", "read_records", "RecordWriter"]
