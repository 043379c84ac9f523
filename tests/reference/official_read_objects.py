"""Runs in the reference environment (.venv-wod): parse an Objects file with the official protos.

Usage: python official_read_objects.py OBJECTS.bin OUT.json

Writes {"objects": [...], "unknown_fields": n, "create_submission_equal": bool}: every
object's fields (``present``: the fields set, by name), the number of unknown fields
over all objects and labels, and whether the bytes as WOD's create_submission reads them
(one trailing '\\n' stripped) parse to the same message.
This file is not part of the conquer package: it imports waymo_open_dataset.
"""

import json
import sys

from google.protobuf import unknown_fields
from waymo_open_dataset import label_pb2
from waymo_open_dataset.protos import metrics_pb2


def _unknown(msg) -> int:
    return len(unknown_fields.UnknownFieldSet(msg))


def main() -> None:
    src, dst = sys.argv[1], sys.argv[2]
    data = open(src, "rb").read()
    objects = metrics_pb2.Objects()
    objects.ParseFromString(data)
    stripped = metrics_pb2.Objects()
    stripped.ParseFromString(data[:-1] if data.endswith(b"\n") else data)
    rows, unknown = [], _unknown(objects)
    for o in objects.objects:
        b = o.object.box
        unknown += _unknown(o) + _unknown(o.object) + _unknown(b)
        rows.append({
            "present": [f.name for f, _ in o.ListFields()],
            "label_present": [f.name for f, _ in o.object.ListFields()],
            "box": [b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading],
            "type": o.object.type,
            "type_name": label_pb2.Label.Type.Name(o.object.type),
            "id": o.object.id,
            "score": o.score,
            "context_name": o.context_name,
            "frame_timestamp_micros": o.frame_timestamp_micros,
            "overlap_with_nlz": o.overlap_with_nlz,
            "camera_name": o.camera_name,
        })
    out = {"objects": rows, "unknown_fields": unknown, "create_submission_equal": stripped == objects,
           "no_label_zone_objects": len(objects.no_label_zone_objects)}
    with open(dst, "w") as fh:
        json.dump(out, fh)


if __name__ == "__main__":
    main()
