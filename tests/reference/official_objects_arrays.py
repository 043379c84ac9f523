"""Runs in the reference environment (.venv-wod): a WOD Objects pair -> the official op's input arrays,
as the official compute_detection_metrics_main reads the files.

Usage: python official_objects_arrays.py PRED.bin GT.bin OUT.npz

Parses both files with the official ``metrics_pb2.Objects``; drops ground truth with
``num_lidar_points_in_box <= 0``; a ground-truth level unset or UNKNOWN becomes LEVEL_2 for <= 5
points, else LEVEL_1; frames are the (context_name + "_" + camera_name, timestamp) keys of both
files (compute_detection_metrics_main.cc), numbered in sorted order. Writes the arrays of
conquer/eval/official_op_runner.py. This file is not part of the conquer package.
"""

import sys

import numpy as np
from waymo_open_dataset import label_pb2
from waymo_open_dataset.protos import metrics_pb2


def _read(path):
    objects = metrics_pb2.Objects()
    with open(path, "rb") as fh:
        objects.ParseFromString(fh.read())
    return objects.objects


def _key(o):
    return (f"{o.context_name}_{o.camera_name}", o.frame_timestamp_micros)


def _box(o):
    b = o.object.box
    return [b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading]


def main() -> None:
    pred_path, gt_path, out = sys.argv[1:4]
    pds = list(_read(pred_path))
    gts = [o for o in _read(gt_path) if o.object.num_lidar_points_in_box > 0]
    keys = sorted({_key(o) for o in pds} | {_key(o) for o in gts})
    index = {k: i for i, k in enumerate(keys)}
    levels = []
    for o in gts:
        level = o.object.detection_difficulty_level
        if not o.object.HasField("detection_difficulty_level") or level == label_pb2.Label.UNKNOWN:
            level = label_pb2.Label.LEVEL_2 if o.object.num_lidar_points_in_box <= 5 else label_pb2.Label.LEVEL_1
        levels.append(level)
    np.savez(
        out,
        pd_box=np.array([_box(o) for o in pds], np.float32).reshape(-1, 7),
        pd_type=np.array([o.object.type for o in pds], np.int64),
        pd_score=np.array([o.score for o in pds], np.float32),
        pd_frame=np.array([index[_key(o)] for o in pds], np.int64),
        gt_box=np.array([_box(o) for o in gts], np.float32).reshape(-1, 7),
        gt_type=np.array([o.object.type for o in gts], np.int64),
        gt_frame=np.array([index[_key(o)] for o in gts], np.int64),
        gt_level=np.array(levels, np.int64),
    )


if __name__ == "__main__":
    main()
