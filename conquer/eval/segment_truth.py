"""Ground truth straight from WOD segments (a v1 folder of ``.tfrecord`` files or a v2 root): the laser
labels of every frame, read without decoding a point or preparing a cache.

The table is a cache split's :meth:`~conquer.data.cache.CacheSplit.labels_table` for the same
segments (frame_id, box columns, label, num_points, raw difficulty, id), and the frame list holds
every frame of the segments, frames without labels included.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from conquer.box_table import BOX_COLUMNS
from conquer.data.sources import find_sources
from conquer.errors import ConquerError
from conquer.frame_id import make_frame_id


def segments_ground_truth(path: Path) -> tuple[pa.Table, list[str]]:
    """(GT box table, every frame id) of the segments under ``path``."""
    sources = find_sources(path)
    frame_ids: list[str] = []
    rows: dict[str, list] = {k: [] for k in ("frame_id", "boxes", "label", "num_points", "difficulty", "id")}
    for source in sources:
        for segment, ts, labels in source.labels():
            fid = make_frame_id(segment, ts)
            frame_ids.append(fid)
            rows["frame_id"].append(np.full(len(labels["label"]), fid, dtype=object))
            for key in ("boxes", "label", "num_points", "difficulty", "id"):
                rows[key].append(labels[key])
    if not frame_ids:
        raise ConquerError(f"no frames in the WOD segments of {path}")
    box = np.concatenate(rows["boxes"]).reshape(-1, 7).astype(np.float32)
    table = pa.table({
        "frame_id": pa.array(np.concatenate(rows["frame_id"]).tolist(), pa.string()),
        **{c: box[:, i] for i, c in enumerate(BOX_COLUMNS)},
        **{k: np.concatenate(rows[k]).astype(np.int64) for k in ("label", "num_points", "difficulty")},
        "id": pa.array(np.concatenate(rows["id"]).tolist(), pa.string()),
    })
    return table, frame_ids
