"""Runs in the reference environment (.venv-wod): the official WOD conversion of a segment.

Usage: python official_convert.py SEGMENT.tfrecord OUT.npz [--returns 1,2] [--time]

Writes, per frame i, ``points_i`` [N, 5] (x, y, z, intensity, elongation; by return,
then lidar, as conquer orders them), ``boxes_i`` [M, 7], ``types_i``, ``num_points_i``,
``difficulty_i``, ``ids_i``; and ``seconds`` (conversion time per frame, parse + convert).
This file is not part of the conquer package: it imports TensorFlow and waymo_open_dataset.
"""

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from waymo_open_dataset import dataset_pb2  # noqa: E402
from waymo_open_dataset.utils import frame_utils  # noqa: E402

# protobuf 4.x rejects bytearray in ParseFromString (TypeError: expected bytes, bytearray found).
frame_utils.bytearray = bytes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("segment")
    ap.add_argument("out")
    ap.add_argument("--returns", default="1,2")
    ap.add_argument("--max-frames", type=int, default=0)
    args = ap.parse_args()
    returns = [int(r) for r in args.returns.split(",")]
    tf.config.set_visible_devices([], "GPU")
    out = {}
    seconds = []
    for i, data in enumerate(tf.data.TFRecordDataset(args.segment, compression_type="")):
        if args.max_frames and i >= args.max_frames:
            break
        t0 = time.perf_counter()
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data.numpy())
        range_images, camera_projections, _, top_pose = frame_utils.parse_range_image_and_camera_projection(frame)
        per_return = []
        for ret in returns:
            pts, _ = frame_utils.convert_range_image_to_point_cloud(
                frame, range_images, camera_projections, top_pose, ri_index=ret - 1, keep_polar_features=True
            )
            # keep_polar_features: range, intensity, elongation, x, y, z.
            p = np.concatenate(pts, axis=0)
            per_return.append(np.concatenate([p[:, 3:6], p[:, 1:3]], axis=1))
        seconds.append(time.perf_counter() - t0)
        out[f"points_{i}"] = np.concatenate(per_return, axis=0).astype(np.float32)
        labels = [lab for lab in frame.laser_labels]
        out[f"boxes_{i}"] = np.array(
            [
                [l.box.center_x, l.box.center_y, l.box.center_z, l.box.length, l.box.width, l.box.height, l.box.heading]
                for l in labels
            ]
        ).reshape(-1, 7)
        out[f"types_{i}"] = np.array([l.type for l in labels], dtype=np.int64)
        out[f"num_points_{i}"] = np.array([l.num_lidar_points_in_box for l in labels], dtype=np.int64)
        out[f"difficulty_{i}"] = np.array([l.detection_difficulty_level for l in labels], dtype=np.int64)
        out[f"ids_{i}"] = np.array([l.id for l in labels])
        out[f"timestamp_{i}"] = np.array(frame.timestamp_micros)
        out["context_name"] = np.array(frame.context.name)
    out["seconds"] = np.array(seconds)
    out["frames"] = np.array(len(seconds))
    np.savez(args.out, **out)


if __name__ == "__main__":
    main()
