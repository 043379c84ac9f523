"""The subset of WOD's ``protos/metrics.proto`` that a detection submission needs: ``Objects``.

A ``metrics_pb2.Objects`` file (serialized ``Objects`` message, usually ``*.bin``) is
what the WOD ``create_submission`` tool reads and wraps into a ``submission_pb2.Submission``.
Field numbers, types, defaults and the ``waymo.open_dataset`` package name are those of
the official protos (checked against waymo-open-dataset 1.6.7):

* ``Object``: ``object`` 1 (Label), ``score`` 2 (float, default 1.0),
  ``overlap_with_nlz`` 3 (bool), ``context_name`` 4 (string),
  ``frame_timestamp_micros`` 5 (int64), ``camera_name`` 6 (enum CameraName.Name).
* ``Objects``: ``objects`` 1 (repeated Object). Its field 2, ``no_label_zone_objects``,
  is not defined here (parsed files keep it as unknown fields).

The descriptors are a second file in the private pool of :mod:`conquer.wod.protos`,
importing its ``Label`` / ``Label.Box``, so the ``object`` field *is* that ``Label``.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2

from conquer.wod import protos as _protos

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_PKG = _protos._PKG

# CameraName.Name values (dataset.proto).
CAMERA_NAMES: tuple[tuple[str, int], ...] = (
    ("UNKNOWN", 0),
    ("FRONT", 1),
    ("FRONT_LEFT", 2),
    ("FRONT_RIGHT", 3),
    ("SIDE_LEFT", 4),
    ("SIDE_RIGHT", 5),
    ("REAR_LEFT", 6),
    ("REAR", 7),
    ("REAR_RIGHT", 8),
)


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="conquer/wod_submission_subset.proto",
        package=_PKG,
        syntax="proto2",
        dependency=[_protos._FILE.name],
    )
    camera = fdp.message_type.add(name="CameraName")
    enum = camera.enum_type.add(name="Name")
    for name, number in CAMERA_NAMES:
        enum.value.add(name=name, number=number)

    obj = fdp.message_type.add(name="Object")
    obj.field.add(name="object", number=1, label=_OPT, type=_F.TYPE_MESSAGE, type_name=f".{_PKG}.Label")
    obj.field.add(name="score", number=2, label=_OPT, type=_F.TYPE_FLOAT, default_value="1")
    obj.field.add(name="overlap_with_nlz", number=3, label=_OPT, type=_F.TYPE_BOOL)
    obj.field.add(name="context_name", number=4, label=_OPT, type=_F.TYPE_STRING)
    obj.field.add(name="frame_timestamp_micros", number=5, label=_OPT, type=_F.TYPE_INT64)
    obj.field.add(
        name="camera_name", number=6, label=_OPT, type=_F.TYPE_ENUM, type_name=f".{_PKG}.CameraName.Name"
    )

    objs = fdp.message_type.add(name="Objects")
    objs.field.add(name="objects", number=1, label=_REP, type=_F.TYPE_MESSAGE, type_name=f".{_PKG}.Object")
    return fdp


_FILE = _protos._POOL.Add(_build_file())

Object = _protos._cls("Object")
Objects = _protos._cls("Objects")
CameraName = _protos._cls("CameraName")
