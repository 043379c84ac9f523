"""GT database for GT-Aug: the points of every labelled object of the train split.

One parquet file per segment under ``<train split>/_gt_database/``, one row per object:
``frame_id``, ``object_id``, ``label`` (WOD type code), ``box`` (7 floats, vehicle
frame), ``num_points``, ``difficulty``, and ``points`` (x, y, z, intensity, elongation,
with x, y, z relative to the box centre, as OpenPCDet stores them). Objects of the
configured classes with at least ``gt_database_min_points`` points are kept.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from conquer.classes import CLASS_NAMES, CLASS_TYPES
from conquer.config import PrepareConfig
from conquer.data.layout import GT_DATABASE_DIR
from conquer.errors import ConquerError, first_line
from conquer.ops.boxes import points_in_boxes_pairs

_SCHEMA = pa.schema(
    [
        ("frame_id", pa.string()),
        ("object_id", pa.string()),
        ("label", pa.int8()),
        ("box", pa.list_(pa.float32(), 7)),
        ("num_points", pa.int32()),
        ("difficulty", pa.int8()),
        ("points", pa.list_(pa.list_(pa.float32(), 5))),
    ]
)


def gt_schema() -> pa.Schema:
    """Arrow schema of a GT database file."""
    return _SCHEMA


def object_rows(frame: dict, cfg: PrepareConfig, frame_index: int = 0) -> pa.Table:
    """The GT-database rows of one frame (see :func:`conquer.data.prepare.build_frame`), the
    ``frame_index``-th of its segment: a class is kept from every ``gt_database_frame_step``-th frame."""
    step = dict(zip(CLASS_NAMES, cfg.gt_database_frame_step))
    types = {CLASS_TYPES[CLASS_NAMES.index(c)] for c in cfg.gt_database_classes if frame_index % step[c] == 0}
    boxes = frame["gt_boxes"].astype(np.float64)
    points = frame["points"]
    point_idx, box_idx = points_in_boxes_pairs(points, boxes)  # sorted by box
    counts = np.bincount(box_idx, minlength=len(boxes))
    keep = np.flatnonzero(np.isin(frame["gt_label"], list(types)) & (counts >= cfg.gt_database_min_points))
    if len(keep) == 0:
        return _SCHEMA.empty_table()
    # Objects' points, concatenated object after object, relative to each box centre.
    new_index = np.full(len(boxes), -1)
    new_index[keep] = np.arange(len(keep))
    sel = new_index[box_idx] >= 0
    point_idx, obj_idx = point_idx[sel], new_index[box_idx[sel]]
    rel = points[point_idx].copy()
    rel[:, :3] -= boxes[keep][obj_idx, :3].astype(np.float32)
    offsets = np.r_[0, np.cumsum(np.bincount(obj_idx, minlength=len(keep)))].astype(np.int32)
    pts = pa.ListArray.from_arrays(
        pa.array(offsets), pa.FixedSizeListArray.from_arrays(pa.array(rel.reshape(-1), pa.float32()), 5)
    )
    return pa.table(
        {
            "frame_id": pa.array([frame["frame_id"]] * len(keep), pa.string()),
            "object_id": pa.array([str(frame["gt_id"][k]) for k in keep], pa.string()),
            "label": pa.array(frame["gt_label"][keep], pa.int8()),
            "box": pa.FixedSizeListArray.from_arrays(pa.array(boxes[keep].reshape(-1), pa.float32()), 7),
            "num_points": pa.array(counts[keep], pa.int32()),
            "difficulty": pa.array(frame["gt_difficulty"][keep], pa.int8()),
            "points": pts,
        },
        schema=_SCHEMA,
    )


class GTDatabaseError(ConquerError):
    """GT-Aug asked for but the split's GT database is missing, empty or damaged."""


#: The two ways on when GT-Aug has no usable GT database.
_FIX = "prepare the split again (conquer prepare ... --split train writes it) or train without GT-Aug " \
       "(--set train.augment.gt_aug=false)"


def _read_file(f: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(f, schema=_SCHEMA, columns=columns, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as exc:
        raise GTDatabaseError(f"GT database file {f} is damaged or truncated ({type(exc).__name__}: "
                              f"{first_line(exc)}); {_FIX}") from None


def read_gt_database(split_dir: str | Path, classes: Iterable[str] | None = None, min_points: int = 0) -> pa.Table:
    """The GT-database objects of a prepared train split (optionally of some classes, with at
    least ``min_points`` points: GT-Aug's ``gt_aug_min_points`` on top of prepare's filters); a
    damaged file is a :class:`GTDatabaseError` naming it."""
    folder = Path(split_dir) / GT_DATABASE_DIR
    files = sorted(folder.glob("*.parquet"))
    if not files:
        return _SCHEMA.empty_table()
    table = pa.concat_tables(_read_file(f) for f in files)
    if classes is not None:
        codes = [CLASS_TYPES[CLASS_NAMES.index(c)] for c in classes]
        table = table.filter(pc.is_in(table.column("label"), pa.array(codes, pa.int8())))
    if min_points > 0:
        table = table.filter(pc.greater_equal(table.column("num_points"), min_points))
    return table


def require_gt_database(split_dir: str | Path, classes: Iterable[str]) -> int:
    """The number of GT-database objects of ``classes`` in the split; a missing, empty or
    damaged database is a :class:`GTDatabaseError` saying the two ways on (GT-Aug is part of
    the recipe: training on without it would make the run's config say what it did not do)."""
    folder = Path(split_dir) / GT_DATABASE_DIR
    files = sorted(folder.glob("*.parquet"))
    if not files:
        raise GTDatabaseError(f"GT-Aug is on (train.augment.gt_aug) but {split_dir} has no GT database "
                              f"({folder} is missing or empty): {_FIX}")
    codes = pa.array([CLASS_TYPES[CLASS_NAMES.index(c)] for c in classes], pa.int8())
    # The labels alone (the points are read by the sampler, in the loader).
    count = sum(pc.sum(pc.is_in(_read_file(f, ["label"]).column("label"), codes)).as_py() or 0 for f in files)
    if count == 0:
        raise GTDatabaseError(f"GT-Aug is on (train.augment.gt_aug) but {split_dir}'s GT database holds no "
                              f"{', '.join(classes)} objects to paste: {_FIX}")
    return count


def gt_database_summary(split_dir: str | Path) -> dict[str, int]:
    """Objects per class name in a split's GT database."""
    table = read_gt_database(split_dir)
    labels = table.column("label").to_numpy() if len(table) else np.zeros(0, np.int8)
    return {name: int((labels == code).sum()) for name, code in zip(CLASS_NAMES, CLASS_TYPES)}
