"""The subset of WOD's ``dataset.proto`` / ``label.proto`` that conquer reads and writes.

Field numbers, types and the ``waymo.open_dataset`` package name are those of the
official protos (checked against waymo-open-dataset 1.6.7), so messages are
wire-compatible both ways: frames written here parse with the official package, and
official frames parse here (fields we do not define, such as camera images, are kept
as unknown fields). The descriptors are built in code so that no ``protoc`` step and
no TensorFlow is needed; they live in a private descriptor pool so they can never
clash with the official generated modules.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_TYPES = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int64": _F.TYPE_INT64,
    "int32": _F.TYPE_INT32,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}
_PKG = "waymo.open_dataset"

# message name -> [(field name, number, label, type or .TypeName, packed)]
# A type starting with "." is a message or enum of this package ("E:" marks enums).
_MESSAGES: dict[str, list[tuple[str, int, int, str, bool]]] = {
    "MatrixShape": [("dims", 1, _REP, "int32", False)],
    "MatrixFloat": [("data", 1, _REP, "float", True), ("shape", 2, _OPT, ".MatrixShape", False)],
    "MatrixInt32": [("data", 1, _REP, "int32", True), ("shape", 2, _OPT, ".MatrixShape", False)],
    "Transform": [("transform", 1, _REP, "double", False)],
    "Polygon2dProto": [
        ("x", 1, _REP, "double", False),
        ("y", 2, _REP, "double", False),
        ("id", 3, _OPT, "string", False),
    ],
    "LaserCalibration": [
        ("name", 1, _OPT, "E:.LaserName.Name", False),
        ("beam_inclinations", 2, _REP, "double", False),
        ("beam_inclination_min", 3, _OPT, "double", False),
        ("beam_inclination_max", 4, _OPT, "double", False),
        ("extrinsic", 5, _OPT, ".Transform", False),
    ],
    "Context": [
        ("name", 1, _OPT, "string", False),
        ("laser_calibrations", 3, _REP, ".LaserCalibration", False),
        ("stats", 4, _OPT, ".Context.Stats", False),
    ],
    "Context.Stats": [
        ("laser_object_counts", 1, _REP, ".Context.Stats.ObjectCount", False),
        ("time_of_day", 2, _OPT, "string", False),
        ("location", 3, _OPT, "string", False),
        ("weather", 4, _OPT, "string", False),
    ],
    "Context.Stats.ObjectCount": [
        ("type", 1, _OPT, "E:.Label.Type", False),
        ("count", 2, _OPT, "int32", False),
    ],
    "RangeImage": [
        ("range_image_compressed", 2, _OPT, "bytes", False),
        ("camera_projection_compressed", 3, _OPT, "bytes", False),
        ("range_image_pose_compressed", 4, _OPT, "bytes", False),
        ("range_image_flow_compressed", 5, _OPT, "bytes", False),
        ("segmentation_label_compressed", 6, _OPT, "bytes", False),
    ],
    "Laser": [
        ("name", 1, _OPT, "E:.LaserName.Name", False),
        ("ri_return1", 2, _OPT, ".RangeImage", False),
        ("ri_return2", 3, _OPT, ".RangeImage", False),
    ],
    "Label": [
        ("box", 1, _OPT, ".Label.Box", False),
        ("metadata", 2, _OPT, ".Label.Metadata", False),
        ("type", 3, _OPT, "E:.Label.Type", False),
        ("id", 4, _OPT, "string", False),
        ("detection_difficulty_level", 5, _OPT, "E:.Label.DifficultyLevel", False),
        ("tracking_difficulty_level", 6, _OPT, "E:.Label.DifficultyLevel", False),
        ("num_lidar_points_in_box", 7, _OPT, "int32", False),
        ("num_top_lidar_points_in_box", 13, _OPT, "int32", False),
    ],
    "Label.Box": [
        ("center_x", 1, _OPT, "double", False),
        ("center_y", 2, _OPT, "double", False),
        ("center_z", 3, _OPT, "double", False),
        ("width", 4, _OPT, "double", False),
        ("length", 5, _OPT, "double", False),
        ("height", 6, _OPT, "double", False),
        ("heading", 7, _OPT, "double", False),
    ],
    "Label.Metadata": [
        ("speed_x", 1, _OPT, "double", False),
        ("speed_y", 2, _OPT, "double", False),
        ("accel_x", 3, _OPT, "double", False),
        ("accel_y", 4, _OPT, "double", False),
        ("speed_z", 5, _OPT, "double", False),
        ("accel_z", 6, _OPT, "double", False),
    ],
    "Frame": [
        ("context", 1, _OPT, ".Context", False),
        ("timestamp_micros", 2, _OPT, "int64", False),
        ("pose", 3, _OPT, ".Transform", False),
        ("lasers", 5, _REP, ".Laser", False),
        ("laser_labels", 6, _REP, ".Label", False),
        ("no_label_zones", 7, _REP, ".Polygon2dProto", False),
    ],
    "LaserName": [],
}

# enum full name (relative) -> [(value name, number)]
_ENUMS: dict[str, list[tuple[str, int]]] = {
    "LaserName.Name": [("UNKNOWN", 0), ("TOP", 1), ("FRONT", 2), ("SIDE_LEFT", 3), ("SIDE_RIGHT", 4), ("REAR", 5)],
    "Label.Type": [
        ("TYPE_UNKNOWN", 0),
        ("TYPE_VEHICLE", 1),
        ("TYPE_PEDESTRIAN", 2),
        ("TYPE_SIGN", 3),
        ("TYPE_CYCLIST", 4),
    ],
    "Label.DifficultyLevel": [("UNKNOWN", 0), ("LEVEL_1", 1), ("LEVEL_2", 2)],
}


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name="conquer/wod_subset.proto", package=_PKG, syntax="proto2")
    protos: dict[str, descriptor_pb2.DescriptorProto] = {}
    # Parents before children: sorting by depth gives that order.
    for full in sorted(_MESSAGES, key=lambda n: n.count(".")):
        parent, _, short = full.rpartition(".")
        container = protos[parent].nested_type if parent else fdp.message_type
        protos[full] = container.add(name=short)
    for full, fields in _MESSAGES.items():
        msg = protos[full]
        for name, number, label, ftype, packed in fields:
            field = msg.field.add(name=name, number=number, label=label)
            if ftype.startswith("E:"):
                field.type = _F.TYPE_ENUM
                field.type_name = f".{_PKG}{ftype[2:]}"
            elif ftype.startswith("."):
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{_PKG}{ftype}"
            else:
                field.type = _TYPES[ftype]
            if packed:
                field.options.packed = True
    for full, values in _ENUMS.items():
        parent, _, short = full.rpartition(".")
        enum = protos[parent].enum_type.add(name=short)
        for vname, number in values:
            enum.value.add(name=vname, number=number)
    return fdp


_POOL = descriptor_pool.DescriptorPool()
_FILE = _POOL.Add(_build_file())


def _cls(name: str):
    desc = _POOL.FindMessageTypeByName(f"{_PKG}.{name}")
    if hasattr(message_factory, "GetMessageClass"):
        return message_factory.GetMessageClass(desc)
    return message_factory.MessageFactory(_POOL).GetPrototype(desc)  # protobuf < 4.22


Frame = _cls("Frame")
Context = _cls("Context")
LaserCalibration = _cls("LaserCalibration")
Laser = _cls("Laser")
RangeImage = _cls("RangeImage")
MatrixFloat = _cls("MatrixFloat")
MatrixInt32 = _cls("MatrixInt32")
MatrixShape = _cls("MatrixShape")
Transform = _cls("Transform")
Label = _cls("Label")
Polygon2dProto = _cls("Polygon2dProto")

# LaserName.Name values.
LASER_UNKNOWN, TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR = range(6)
LASER_NAMES = {TOP: "TOP", FRONT: "FRONT", SIDE_LEFT: "SIDE_LEFT", SIDE_RIGHT: "SIDE_RIGHT", REAR: "REAR"}
# Label.DifficultyLevel values.
DIFFICULTY_UNKNOWN, LEVEL_1, LEVEL_2 = 0, 1, 2
