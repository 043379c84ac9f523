"""Runs in the reference environment (.venv-wod), NOT in conquer's: the official WOD metric op.

Not imported by conquer (it needs TensorFlow and waymo_open_dataset); conquer runs it
as a script through :mod:`conquer.eval.official_backend`.

Usage: python official_op_runner.py IN.npz OUT.json [--no-range] [--repeat N]

IN.npz holds ``pd_box`` [N, 7] float32, ``pd_type`` int, ``pd_score`` float32,
``pd_frame`` int64, ``gt_box`` [M, 7], ``gt_type``, ``gt_frame``, ``gt_level`` (the
effective difficulty level, 0-point GTs already removed, as the op expects).
OUT.json maps breakdown names (e.g. ``OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2``,
``RANGE_TYPE_PEDESTRIAN_[30, 50)_LEVEL_1``) to ``{"AP": .., "APH": ..}``, plus
``"seconds"``: wall time of the op (best of --repeat runs).
"""

import argparse
import json
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from google.protobuf import text_format  # noqa: E402
from waymo_open_dataset.metrics.ops import py_metrics_ops  # noqa: E402
from waymo_open_dataset.metrics.python import config_util_py  # noqa: E402
from waymo_open_dataset.protos import metrics_pb2  # noqa: E402


def build_config(with_range: bool) -> metrics_pb2.Config:
    """The standard WOD detection config (as OpenPCDet's and the WOD tutorial's)."""
    config = metrics_pb2.Config()
    text = """
    breakdown_generator_ids: OBJECT_TYPE
    difficulties { levels: 1 levels: 2 }
    matcher_type: TYPE_HUNGARIAN
    iou_thresholds: 0.0
    iou_thresholds: 0.7
    iou_thresholds: 0.5
    iou_thresholds: 0.5
    iou_thresholds: 0.5
    box_type: TYPE_3D
    """
    if with_range:
        text += "breakdown_generator_ids: RANGE\ndifficulties { levels: 1 levels: 2 }\n"
    text_format.Merge(text, config)
    for x in range(100):
        config.score_cutoffs.append(x * 0.01)
    config.score_cutoffs.append(1.0)
    return config


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("inp")
    ap.add_argument("out")
    ap.add_argument("--no-range", action="store_true")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    tf.config.set_visible_devices([], "GPU")
    d = np.load(args.inp)
    config = build_config(not args.no_range)
    names = config_util_py.get_breakdown_names_from_config(config)
    best = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        result = py_metrics_ops.detection_metrics(
            prediction_bbox=tf.constant(d["pd_box"], tf.float32),
            prediction_type=tf.constant(d["pd_type"], tf.uint8),
            prediction_score=tf.constant(d["pd_score"], tf.float32),
            prediction_frame_id=tf.constant(d["pd_frame"], tf.int64),
            prediction_overlap_nlz=tf.zeros(len(d["pd_score"]), tf.bool),
            ground_truth_bbox=tf.constant(d["gt_box"], tf.float32),
            ground_truth_type=tf.constant(d["gt_type"], tf.uint8),
            ground_truth_frame_id=tf.constant(d["gt_frame"], tf.int64),
            ground_truth_difficulty=tf.constant(d["gt_level"], tf.uint8),
            config=config.SerializeToString(),
        )
        ap_, aph = result[0].numpy(), result[1].numpy()
        best = min(best, time.perf_counter() - t0)
    out = {name: {"AP": float(a), "APH": float(h)} for name, a, h in zip(names, ap_, aph)}
    out["seconds"] = best
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
