"""The WOD v2 (parquet) layout: component folders, their columns and arrow types.

A v2 root holds one folder per component (``lidar/``, ``lidar_pose/``, ...), each with one
``<segment context name>.parquet`` per segment. The names and types below are the official
ones, copied from the ``waymo_open_dataset.v2`` component dataclasses (1.6.7: ``cls.schema()``
of ``LiDARComponent``, ``LiDARPoseComponent``, ``LiDARCalibrationComponent``,
``VehiclePoseComponent``, ``LiDARBoxComponent``, ``StatsComponent``); a reference test
compares them with that package's own. Value conventions are v1's: laser names TOP 1 ..
REAR 5, box types 1 Vehicle / 2 Pedestrian / 3 Sign / 4 Cyclist, difficulty 0 / 1 / 2.
"""

from __future__ import annotations

import pyarrow as pa

SEGMENT = "key.segment_context_name"
TIMESTAMP = "key.frame_timestamp_micros"
LASER = "key.laser_name"
OBJECT_ID = "key.laser_object_id"

LIDAR, LIDAR_POSE, CALIBRATION, VEHICLE_POSE, BOX, STATS = (
    "lidar", "lidar_pose", "lidar_calibration", "vehicle_pose", "lidar_box", "stats")
#: The components ``conquer prepare`` reads (``stats`` is optional and not read).
REQUIRED = (LIDAR, LIDAR_POSE, CALIBRATION, VEHICLE_POSE, BOX)
#: Folder names of every v2 component, to recognise a v2 root.
ALL_TAGS = frozenset({
    "camera_box", "camera_calibration", "camera_hkp", "camera_image", "camera_segmentation",
    "camera_to_lidar_box_association", "lidar_box", "lidar_calibration", "lidar_camera_projection",
    "lidar_camera_synced_box", "lidar", "lidar_hkp", "lidar_pose", "lidar_segmentation", "projected_lidar_box",
    "stats", "vehicle_pose", "object_asset_lidar_sensor", "object_asset_camera_sensor", "object_asset_auto_label",
    "object_asset_ray", "object_asset_ray_compressed", "object_asset_refined_pose",
})


#: The dataclass names that prefix the range image columns of the two range image components.
_RANGE_IMAGE_CLASS = {LIDAR: "LiDARComponent", LIDAR_POSE: "LiDARPoseComponent"}


def range_image_column(component: str, ret: int, part: str) -> str:
    """``[LiDARComponent].range_image_return1.values`` for (``lidar``, 1, ``values``) etc."""
    return f"[{_RANGE_IMAGE_CLASS[component]}].range_image_return{ret}.{part}"


def _range_image(component: str, ret: int) -> list[tuple[str, pa.DataType]]:
    return [(range_image_column(component, ret, "values"), pa.list_(pa.float32())),
            (range_image_column(component, ret, "shape"), pa.list_(pa.int32(), 3))]


_CAL = "[LiDARCalibrationComponent]"
_BOX = "[LiDARBoxComponent]"
_STATS = "[StatsComponent]"
EXTRINSIC = f"{_CAL}.extrinsic.transform"
INCLINATION_MIN = f"{_CAL}.beam_inclination.min"
INCLINATION_MAX = f"{_CAL}.beam_inclination.max"
INCLINATION_VALUES = f"{_CAL}.beam_inclination.values"
WORLD_FROM_VEHICLE = "[VehiclePoseComponent].world_from_vehicle.transform"


def box_column(name: str) -> str:
    """``[LiDARBoxComponent].box.center.x`` for ``box.center.x`` etc."""
    return f"{_BOX}.{name}"


_BOX_FIELDS = [("box.center.x", pa.float64()), ("box.center.y", pa.float64()), ("box.center.z", pa.float64()),
               ("box.size.x", pa.float64()), ("box.size.y", pa.float64()), ("box.size.z", pa.float64()),
               ("box.heading", pa.float64()), ("type", pa.int8()), ("num_lidar_points_in_box", pa.int64()),
               ("num_top_lidar_points_in_box", pa.int64()), ("speed.x", pa.float64()), ("speed.y", pa.float64()),
               ("speed.z", pa.float64()), ("acceleration.x", pa.float64()), ("acceleration.y", pa.float64()),
               ("acceleration.z", pa.float64()), ("difficulty_level.detection", pa.int8()),
               ("difficulty_level.tracking", pa.int8())]

_FRAME_KEY = [(SEGMENT, pa.string()), (TIMESTAMP, pa.int64())]

SCHEMAS: dict[str, pa.Schema] = {
    LIDAR: pa.schema([*_FRAME_KEY, (LASER, pa.int8()), *_range_image(LIDAR, 1), *_range_image(LIDAR, 2)]),
    LIDAR_POSE: pa.schema([*_FRAME_KEY, (LASER, pa.int8()), *_range_image(LIDAR_POSE, 1)]),
    CALIBRATION: pa.schema([(SEGMENT, pa.string()), (LASER, pa.int8()), (EXTRINSIC, pa.list_(pa.float64(), 16)),
                            (INCLINATION_MIN, pa.float64()), (INCLINATION_MAX, pa.float64()),
                            (INCLINATION_VALUES, pa.list_(pa.float64()))]),
    VEHICLE_POSE: pa.schema([*_FRAME_KEY, (WORLD_FROM_VEHICLE, pa.list_(pa.float64(), 16))]),
    BOX: pa.schema([*_FRAME_KEY, (OBJECT_ID, pa.string()), *[(box_column(n), t) for n, t in _BOX_FIELDS]]),
    STATS: pa.schema([*_FRAME_KEY, (f"{_STATS}.time_of_day", pa.string()), (f"{_STATS}.location", pa.string()),
                      (f"{_STATS}.weather", pa.string()),
                      (f"{_STATS}.lidar_object_counts.types", pa.list_(pa.int8())),
                      (f"{_STATS}.lidar_object_counts.counts", pa.list_(pa.int32())),
                      (f"{_STATS}.camera_object_counts.types", pa.list_(pa.int8())),
                      (f"{_STATS}.camera_object_counts.counts", pa.list_(pa.int32()))]),
}
