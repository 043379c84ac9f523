"""Runs in the reference environment (.venv-wod): re-encode a segment with the official tools.

Usage: python official_rewrite.py IN.tfrecord OUT.tfrecord

Each frame is parsed with the official ``dataset_pb2.Frame`` and given fields conquer
does not define (a camera image with JPEG-like bytes, a camera calibration, camera
labels), then written with TensorFlow's own ``tf.io.TFRecordWriter``. conquer must read
the result exactly as it reads the original.
"""

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import tensorflow as tf  # noqa: E402
from waymo_open_dataset import dataset_pb2  # noqa: E402


def main() -> None:
    src, dst = sys.argv[1], sys.argv[2]
    with tf.io.TFRecordWriter(dst) as writer:
        for data in tf.data.TFRecordDataset(src, compression_type=""):
            frame = dataset_pb2.Frame()
            frame.ParseFromString(data.numpy())
            image = frame.images.add()
            image.name = dataset_pb2.CameraName.FRONT
            image.image = bytes(range(256)) * 64
            cal = frame.context.camera_calibrations.add()
            cal.name = dataset_pb2.CameraName.FRONT
            cal.intrinsic.extend([2000.0, 2000.0, 960.0, 640.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            cal.width, cal.height = 1920, 1280
            cam_labels = frame.camera_labels.add()
            cam_labels.name = dataset_pb2.CameraName.FRONT
            lab = cam_labels.labels.add()
            lab.box.center_x, lab.box.center_y, lab.box.length, lab.box.width = 100.0, 200.0, 30.0, 60.0
            lab.type = 2
            writer.write(frame.SerializeToString())


if __name__ == "__main__":
    main()
