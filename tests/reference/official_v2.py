"""Runs in the reference environment (.venv-wod): the official WOD v2 (parquet) components.

Usage:
  python official_v2.py write SEGMENT.tfrecord ROOT [--strict]
      v1 Frames -> ROOT/<tag>/<segment context name>.parquet for the tags lidar, lidar_pose,
      lidar_calibration, vehicle_pose, lidar_box, stats, with the official compat_v1 extractors,
      ``Component.to_flatten_dict`` rows and the official ``cls.schema()`` (pyarrow default writer).
  python official_v2.py schema OUT.json
      {tag: [[column name, str(arrow type)], ...]} for those six tags.
  python official_v2.py points ROOT OUT.npz [--returns 1,2] [--segment NAME] [--keep-internal-float32]
      reads a v2 root (pandas + v2.merge + Component.from_dict, as the official v2 tutorial) and
      converts every frame with v2.perception.utils.lidar_utils.convert_range_image_to_point_cloud,
      once as the official code runs it (``points32_i``) and once in float64 (``points64_i``).

Per frame i (sorted by timestamp): ``points32_i`` / ``points64_i`` [N, 5] (x, y, z, intensity,
elongation; by return, then laser_name ascending, then range image row-major), ``timestamp_i``,
``boxes_i`` [M, 7], ``types_i``, ``num_points_i``, ``difficulty_i``, ``ids_i`` (lidar_box table
row order); and ``frames``, ``context_name``, ``seconds32`` / ``seconds64`` (conversion time per frame).

float64: the official lidar_utils.convert_range_image_to_cartesian calls
range_image_utils.extract_point_cloud_from_range_image without ``dtype``, whose default
(tf.float32) casts every input to float32 internally and casts the result back to the range
image dtype: float64 inputs alone give a float64 tensor computed in float32. The float64 run
therefore also sets that official ``dtype`` argument to tf.float64 (unless
--keep-internal-float32, a diagnostic) and checks that every call saw float64 inputs and
returned float64.
This file is not part of the conquer package: it imports TensorFlow and waymo_open_dataset.
"""

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import tensorflow as tf  # noqa: E402
from waymo_open_dataset import dataset_pb2, v2  # noqa: E402
from waymo_open_dataset.utils import range_image_utils  # noqa: E402
from waymo_open_dataset.v2 import column_types  # noqa: E402
from waymo_open_dataset.v2.perception.compat_v1 import box as compat_box  # noqa: E402
from waymo_open_dataset.v2.perception.compat_v1 import context as compat_context  # noqa: E402
from waymo_open_dataset.v2.perception.compat_v1 import interfaces  # noqa: E402
from waymo_open_dataset.v2.perception.compat_v1 import lidar as compat_lidar  # noqa: E402
from waymo_open_dataset.v2.perception.compat_v1 import pose as compat_pose  # noqa: E402
from waymo_open_dataset.v2.perception.utils import lidar_utils  # noqa: E402

# protobuf 4.x rejects bytearray in FromString (TypeError: expected bytes, bytearray found);
# lidar_utils.parse_range_image passes bytearray(...) to MatrixFloat.FromString.
lidar_utils.bytearray = bytes

COMPONENTS = {
    "lidar": v2.LiDARComponent,
    "lidar_pose": v2.LiDARPoseComponent,
    "lidar_calibration": v2.LiDARCalibrationComponent,
    "vehicle_pose": v2.VehiclePoseComponent,
    "lidar_box": v2.LiDARBoxComponent,
    "stats": v2.StatsComponent,
}
for _tag, _cls in COMPONENTS.items():
    assert v2.TAG_BY_COMPONENT[_cls] == _tag, (_tag, _cls)

TOP = 1
TS = "key.frame_timestamp_micros"
SEG = "key.segment_context_name"
LASER = "key.laser_name"


# ----------------------------------------------------------------------------- write


MISSING_METADATA = {"speed": 0, "accel": 0}  # labels whose metadata lacks speed_x/y or accel_x/y


def extract_box(frame: dataset_pb2.Frame, label, strict: bool) -> list:
    """compat_v1 LiDARBoxComponentExtractor on one label.

    The official extractor asserts that a label with ``metadata`` has both speed_x/y and accel_x/y
    (compat_v1/box.py _get_metadata_vector). Real WOD labels have both; a label lacking one pair
    is extracted (unless ``strict``) from a copy with that pair set to 0, and the resulting vector
    is then set to None (null columns), the v2 representation of an absent vector.
    """
    extractor = compat_box.LiDARBoxComponentExtractor()
    absent = []
    if not strict and label.HasField("metadata"):
        absent = [p for p in ("speed", "accel") if not all(label.metadata.HasField(f"{p}_{c}") for c in "xy")]
    if not absent:
        return list(extractor(interfaces.LiDARLabelComponentSrc(frame=frame, lidar_label=label)))
    patched = type(label)()
    patched.CopyFrom(label)
    for p in absent:
        MISSING_METADATA[p] += 1
        for c in "xyz":
            patched.metadata.ClearField(f"{p}_{c}")
        patched.metadata.SetInParent()
        setattr(patched.metadata, f"{p}_x", 0.0)
        setattr(patched.metadata, f"{p}_y", 0.0)
    field = {"speed": "speed", "accel": "acceleration"}
    return [
        dataclasses.replace(c, **{field[p]: None for p in absent})
        for c in extractor(interfaces.LiDARLabelComponentSrc(frame=frame, lidar_label=patched))
    ]


def extract_frame(frame: dataset_pb2.Frame, first: bool, strict: bool = False) -> dict[str, list]:
    """Official compat_v1 extractors on one Frame: {tag: [component, ...]} in extractor order."""
    out: dict[str, list] = {tag: [] for tag in COMPONENTS}
    lidar_x = compat_lidar.LiDARComponentExtractor()
    lidar_pose_x = compat_lidar.LiDARPoseComponentExtractor()
    for laser in frame.lasers:
        src = interfaces.LiDARComponentSrc(frame=frame, laser=laser)
        out["lidar"].extend(lidar_x(src))
        out["lidar_pose"].extend(lidar_pose_x(src))
    if first:  # segment component: one row per laser, from the first frame's context
        calib_x = compat_context.LiDARCalibrationComponentExtractor()
        for calibration in frame.context.laser_calibrations:
            src = interfaces.LiDARCalibrationComponentSrc(frame=frame, lidar_calibration=calibration)
            out["lidar_calibration"].extend(calib_x(src))
    frame_src = interfaces.FrameComponentSrc(frame=frame)
    out["vehicle_pose"].extend(compat_pose.VehiclePoseFrameExtractor()(frame_src))
    for label in frame.laser_labels:
        out["lidar_box"].extend(extract_box(frame, label, strict))
    out["stats"].extend(compat_context.StatsComponentExtractor()(frame_src))
    return out


def cmd_write(args: argparse.Namespace) -> None:
    tf.config.set_visible_devices([], "GPU")
    schemas = {tag: cls.schema() for tag, cls in COMPONENTS.items()}
    tables: dict[str, list[pa.Table]] = {tag: [] for tag in COMPONENTS}
    context_name = None
    for i, data in enumerate(tf.data.TFRecordDataset(args.segment, compression_type="")):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data.numpy())
        if context_name is None:
            context_name = frame.context.name
        elif frame.context.name != context_name:
            raise SystemExit(f"frame {i}: context {frame.context.name!r} != {context_name!r}")
        for tag, comps in extract_frame(frame, first=i == 0, strict=args.strict).items():
            for c in comps:
                assert isinstance(c, COMPONENTS[tag]), (tag, type(c))
            # Convert per frame: arrow arrays are far smaller than the python lists of the rows.
            rows = [c.to_flatten_dict() for c in comps]
            tables[tag].append(pa.Table.from_pylist(rows, schema=schemas[tag]))
    if context_name is None:
        raise SystemExit(f"{args.segment}: no frames")
    root = Path(args.root)
    for tag, parts in tables.items():
        (root / tag).mkdir(parents=True, exist_ok=True)
        table = pa.concat_tables(parts) if parts else schemas[tag].empty_table()
        assert table.schema.equals(schemas[tag]), tag
        pq.write_table(table, root / tag / f"{context_name}.parquet")
    for p, n in MISSING_METADATA.items():
        if n:
            print(f"warning: {n} labels with metadata but no {p}_x/y: written as null", file=sys.stderr)


# ----------------------------------------------------------------------------- schema


def cmd_schema(args: argparse.Namespace) -> None:
    out = {tag: [[f.name, str(f.type)] for f in cls.schema()] for tag, cls in COMPONENTS.items()}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


# ----------------------------------------------------------------------------- points


def read_component(root: Path, tag: str, segment: str) -> pd.DataFrame:
    table = pq.read_table(root / tag / f"{segment}.parquet")
    expected = COMPONENTS[tag].schema()
    if not table.schema.remove_metadata().equals(expected):
        raise SystemExit(f"{root / tag}: schema differs from the official {COMPONENTS[tag].__name__}.schema()")
    return table.to_pandas()


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and np.isnan(value))


def _f64(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def to_float64(ri, calibration, pixel_pose, frame_pose):
    """New frozen components whose values are float64 numpy arrays (so .tensor is float64)."""
    ri64 = dataclasses.replace(ri, values=_f64(ri.values))
    incl = calibration.beam_inclination
    incl64 = dataclasses.replace(
        incl,
        min=np.float64(incl.min),
        max=np.float64(incl.max),
        values=None if incl.values is None else _f64(incl.values),
    )
    calib64 = dataclasses.replace(
        calibration,
        extrinsic=column_types.Transform(transform=_f64(calibration.extrinsic.transform)),
        beam_inclination=incl64,
    )
    pose64 = None if pixel_pose is None else dataclasses.replace(pixel_pose, values=_f64(pixel_pose.values))
    frame64 = None
    if frame_pose is not None:
        frame64 = dataclasses.replace(
            frame_pose,
            world_from_vehicle=column_types.Transform(transform=_f64(frame_pose.world_from_vehicle.transform)),
        )
    return ri64, calib64, pose64, frame64


@contextlib.contextmanager
def internal_dtype(dtype, calls: list):
    """Sets the official ``dtype`` argument of range_image_utils.extract_point_cloud_from_range_image.

    lidar_utils.convert_range_image_to_cartesian reaches it as a module attribute, so the patch
    applies there; ``calls`` collects (internal dtype, input dtypes, output dtype) per call.
    """
    original = range_image_utils.extract_point_cloud_from_range_image

    @functools.wraps(original)
    def wrapper(range_image, extrinsic, inclination, pixel_pose=None, frame_pose=None, **kwargs):
        if dtype is not None:
            kwargs["dtype"] = dtype
        out = original(range_image, extrinsic, inclination, pixel_pose=pixel_pose, frame_pose=frame_pose, **kwargs)
        ins = [t.dtype for t in (range_image, extrinsic, inclination, pixel_pose, frame_pose) if t is not None]
        calls.append((kwargs.get("dtype", tf.float32), ins, out.dtype))
        return out

    range_image_utils.extract_point_cloud_from_range_image = wrapper
    try:
        yield
    finally:
        range_image_utils.extract_point_cloud_from_range_image = original


def reorder(points: tf.Tensor) -> np.ndarray:
    # keep_polar_features: range, intensity, elongation, x, y, z -> x, y, z, intensity, elongation.
    p = points.numpy()
    return np.concatenate([p[:, 3:6], p[:, 1:3]], axis=1)


def frame_points(rows: pd.DataFrame, ts: int, returns: list[int], i: int, out: dict, keep32: bool
                 ) -> tuple[float, float]:
    """One frame's official points, float32 and float64, into ``out``; returns the seconds of each."""
    per_return32: dict[int, list] = {r: [] for r in returns}
    per_return64: dict[int, list] = {r: [] for r in returns}
    t32 = t64 = 0.0
    for _, row in rows.iterrows():
        lidar = v2.LiDARComponent.from_dict(row)
        calibration = v2.LiDARCalibrationComponent.from_dict(row)
        if calibration.beam_inclination.values is not None and _missing(calibration.beam_inclination.values):
            calibration = dataclasses.replace(
                calibration, beam_inclination=dataclasses.replace(calibration.beam_inclination, values=None)
            )
        pixel_pose = frame_pose = None
        if int(lidar.key.laser_name) == TOP:
            if _missing(row["[LiDARPoseComponent].range_image_return1.values"]):
                raise SystemExit(f"frame {ts}: TOP lidar has no lidar_pose row")
            pixel_pose = v2.LiDARPoseComponent.from_dict(row).range_image_return1
            frame_pose = v2.VehiclePoseComponent.from_dict(row)
        for r in returns:
            ri = lidar.range_image_returns[r - 1]
            if ri is None or _missing(ri.values):
                continue
            t0 = time.perf_counter()
            calls: list = []
            with internal_dtype(None, calls):
                p32 = lidar_utils.convert_range_image_to_point_cloud(
                    ri, calibration, pixel_pose, frame_pose, keep_polar_features=True
                )
            assert p32.dtype == tf.float32 and len(calls) == 1, (p32.dtype, calls)
            per_return32[r].append(reorder(p32))
            t1 = time.perf_counter()
            calls = []
            with internal_dtype(None if keep32 else tf.float64, calls):
                p64 = lidar_utils.convert_range_image_to_point_cloud(
                    *to_float64(ri, calibration, pixel_pose, frame_pose), keep_polar_features=True
                )
            assert p64.dtype == tf.float64, p64.dtype
            assert len(calls) == 1 and all(d == tf.float64 for d in calls[0][1]), calls
            assert keep32 or calls[0][0] == tf.float64, calls
            per_return64[r].append(reorder(p64))
            t64 += time.perf_counter() - t1
            t32 += t1 - t0
    for name, per_return, dtype in (("points32", per_return32, np.float32), ("points64", per_return64, np.float64)):
        parts = [p for r in returns for p in per_return[r]] or [np.zeros((0, 5))]
        out[f"{name}_{i}"] = np.concatenate(parts).astype(dtype, copy=False)
    return t32, t64


def frame_boxes(rows: pd.DataFrame, i: int, out: dict) -> None:
    """One frame's lidar_box rows (table order) into ``out``."""
    boxes = [v2.LiDARBoxComponent.from_dict(row) for _, row in rows.iterrows()]
    out[f"boxes_{i}"] = np.array([b.box.numpy(np.float64) for b in boxes], dtype=np.float64).reshape(-1, 7)
    out[f"types_{i}"] = np.array([b.type for b in boxes], dtype=np.int64)
    out[f"num_points_{i}"] = np.array([b.num_lidar_points_in_box for b in boxes], dtype=np.int64)
    # difficulty_level is null when the v1 label had neither difficulty set: v1 reads that as 0.
    out[f"difficulty_{i}"] = np.array(
        [0 if _missing(b.difficulty_level.detection) else b.difficulty_level.detection for b in boxes],
        dtype=np.int64,
    )
    out[f"ids_{i}"] = np.array([str(b.key.laser_object_id) for b in boxes], dtype=str)


def cmd_points(args: argparse.Namespace) -> None:
    tf.config.set_visible_devices([], "GPU")
    root = Path(args.root)
    returns = [int(r) for r in args.returns.split(",")]
    segment = args.segment
    if segment is None:
        files = sorted((root / "lidar").glob("*.parquet"))
        if len(files) != 1:
            raise SystemExit(f"{root / 'lidar'}: {len(files)} segments, pass --segment")
        segment = files[0].stem
    lidar_df = read_component(root, "lidar", segment)
    pose_df = read_component(root, "lidar_pose", segment)
    calib_df = read_component(root, "lidar_calibration", segment)
    vpose_df = read_component(root, "vehicle_pose", segment)
    box_df = read_component(root, "lidar_box", segment)
    # As the official v2 tutorial: join components on their shared key columns.
    df = v2.merge(lidar_df, calib_df)
    df = v2.merge(df, pose_df, right_nullable=True)  # lidar_pose: TOP only
    df = v2.merge(df, vpose_df)
    if len(df) != len(lidar_df):
        raise SystemExit(f"{len(lidar_df)} lidar rows but {len(df)} after joining calibration / poses")

    out = {}
    seconds32, seconds64 = [], []
    timestamps = sorted(int(t) for t in lidar_df[TS].unique())
    for i, ts in enumerate(timestamps):
        t32, t64 = frame_points(df[df[TS] == ts].sort_values(LASER, kind="stable"), ts, returns, i, out,
                                args.keep_internal_float32)
        seconds32.append(t32)
        seconds64.append(t64)
        out[f"timestamp_{i}"] = np.array(ts, dtype=np.int64)
        frame_boxes(box_df[box_df[TS] == ts], i, out)
    out["frames"] = np.array(len(timestamps))
    out["context_name"] = np.array(segment)
    out["seconds32"] = np.array(seconds32)
    out["seconds64"] = np.array(seconds64)
    np.savez(args.out, **out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    w = sub.add_parser("write", help="v1 tfrecord -> official v2 parquet components")
    w.add_argument("segment")
    w.add_argument("root")
    w.add_argument("--strict", action="store_true", help="no workaround for labels lacking speed or accel")
    w.set_defaults(fn=cmd_write)
    s = sub.add_parser("schema", help="official arrow schemas as JSON")
    s.add_argument("out")
    s.set_defaults(fn=cmd_schema)
    p = sub.add_parser("points", help="v2 root -> official point clouds (float32 and float64)")
    p.add_argument("root")
    p.add_argument("out")
    p.add_argument("--returns", default="1,2")
    p.add_argument("--segment", default=None, help="segment context name (default: the only one under ROOT)")
    p.add_argument(
        "--keep-internal-float32",
        action="store_true",
        help="diagnostic: float64 inputs but the official default internal dtype (float32)",
    )
    p.set_defaults(fn=cmd_points)
    args = ap.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
