"""WOD ``Objects`` files for tests, written with the protobuf library (an independent encoder from the
decoder under test): ground truth and predictions from flat arrays or box tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from conquer.box_table import BOX_COLUMNS
from conquer.frame_id import split_frame_id
from conquer.wod.submission_protos import Objects


def objects_message(table: pa.Table, ground_truth: bool) -> Objects:
    """One Object per row of a box table (frame_id, box columns, label; score for predictions,
    num_points / difficulty / id for ground truth)."""
    msg = Objects()
    for row in table.to_pylist():
        o = msg.objects.add()
        o.context_name, o.frame_timestamp_micros = split_frame_id(row["frame_id"])
        lab = o.object
        lab.type = int(row["label"])
        b = lab.box
        b.center_x, b.center_y, b.center_z = row["x"], row["y"], row["z"]
        b.length, b.width, b.height, b.heading = row["length"], row["width"], row["height"], row["heading"]
        if ground_truth:
            lab.num_lidar_points_in_box = int(row["num_points"])
            if row["difficulty"]:
                lab.detection_difficulty_level = int(row["difficulty"])
            lab.id = str(row.get("id") or "")
        else:
            o.score = float(row["score"])
    return msg


def write_objects(table: pa.Table, path: Path, ground_truth: bool = False) -> Path:
    path.write_bytes(objects_message(table, ground_truth).SerializeToString())
    return path


def box_table(frame_ids: list[str], box: np.ndarray, label: np.ndarray, **extra) -> pa.Table:
    """A box table from arrays (extra columns by name)."""
    return pa.table({"frame_id": frame_ids, **{c: box[:, i] for i, c in enumerate(BOX_COLUMNS)},
                     "label": label, **extra})
