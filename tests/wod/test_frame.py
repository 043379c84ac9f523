"""The range-image reader against the generator's ray-cast truth (points -> range image -> points)."""

from __future__ import annotations

import numpy as np
import pytest

from conquer.classes import TYPE_SIGN
from conquer.errors import DataError
from conquer.ops.boxes import count_points_in_boxes
from conquer.synth import PRESETS, make_lidars, make_scene, render_frame, segment_name
from conquer.wod import decode_frame, frame_labels, frame_points, protos, read_records


def _frame(preset="tiny", seed=0, index=2):
    p = PRESETS[preset]
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    scene = make_scene(p, rng, name)
    record, truth = render_frame(scene, make_lidars(p), name, index, 10**15, p, rng)
    return record, truth


@pytest.mark.parametrize("preset", ["tiny", "demo"])
def test_points_match_raycast_truth(preset):
    record, truth = _frame(preset)
    pts = frame_points(record)
    assert pts.dtype == np.float32 and pts.shape[1] == 5
    assert pts.shape[0] == truth["hit_points"].shape[0] > 1000
    assert np.abs(pts[:, :3] - truth["hit_points"]).max() < 1e-3


def test_first_return_only():
    record, _ = _frame()
    fd = decode_frame(record)
    first = frame_points(record, returns=(1,))
    second = frame_points(record, returns=(2,))
    assert len(first) == (fd.return_index == 1).sum() and len(second) == (fd.return_index == 2).sum() > 0
    np.testing.assert_array_equal(np.concatenate([first, second]), fd.points)


def test_all_five_lidars_and_nlz_present():
    record, _ = _frame("demo")
    fd = decode_frame(record)
    assert set(np.unique(fd.lidar)) == {protos.TOP, protos.FRONT, protos.SIDE_LEFT, protos.SIDE_RIGHT, protos.REAR}
    assert 0 < fd.nlz.sum() < len(fd.nlz)  # NLZ points are kept, with their flag


def test_top_pixel_pose_is_applied():
    """With the per-pixel pose ignored the TOP points move by the ego motion (metres, not mm)."""
    record, truth = _frame("tiny")
    frame = protos.Frame.FromString(record)
    for laser in frame.lasers:
        if laser.name == protos.TOP:
            laser.ri_return1.range_image_pose_compressed = __import__("zlib").compress(
                _identity_pose(laser.ri_return1.range_image_compressed)
            )
    moved = frame_points(frame.SerializeToString())
    assert np.abs(moved[:, :3] - truth["hit_points"]).max() > 0.05


def _identity_pose(range_image_compressed: bytes) -> bytes:
    from conquer.wod.frame import decode_matrix_float

    shape = decode_matrix_float(range_image_compressed).shape
    m = protos.MatrixFloat()
    m.data.extend([0.0] * (shape[0] * shape[1] * 6))
    m.shape.dims.extend([shape[0], shape[1], 6])
    return m.SerializeToString()


def test_labels_and_point_counts():
    record, truth = _frame("demo")
    labels = frame_labels(record)
    kept = truth["type"] != TYPE_SIGN
    assert set(labels) == {"boxes", "label", "num_points", "difficulty", "id", "speed"}
    assert TYPE_SIGN in truth["type"] and TYPE_SIGN not in labels["label"]  # signs dropped
    np.testing.assert_allclose(labels["boxes"], truth["boxes"][kept], atol=1e-9)
    np.testing.assert_array_equal(labels["num_points"], truth["num_points"][kept])
    # num_lidar_points_in_box is exact: recount the decoded points.
    pts = frame_points(record)
    np.testing.assert_array_equal(count_points_in_boxes(pts, labels["boxes"]), labels["num_points"])
    # Difficulty: LEVEL_2 wherever the box has <= 5 points.
    assert np.all(labels["difficulty"][labels["num_points"] <= 5] == protos.LEVEL_2)
    assert labels["id"].dtype == object and len(set(labels["id"])) == len(labels["id"])


def test_segment_file_frames(tiny_segments):
    ids = []
    for _, record in read_records(tiny_segments[0]):
        fd = decode_frame(record)
        ids.append(fd.frame_id)
        assert fd.frame_id.startswith(fd.segment + "/")
    assert len(ids) == 3 and len(set(ids)) == 3


def test_garbage_record_is_a_data_error():
    with pytest.raises(DataError, match="not a WOD Frame"):
        frame_points(b"\xff\xff\xff\xff garbage")


def test_frame_without_lidar():
    frame = protos.Frame()
    frame.context.name = "seg"
    frame.timestamp_micros = 1
    with pytest.raises(DataError, match="no lidar"):
        frame_points(frame.SerializeToString())


def test_bad_range_image_names_the_lidar():
    record, _ = _frame()
    frame = protos.Frame.FromString(record)
    frame.lasers[1].ri_return1.range_image_compressed = b"not zlib"
    with pytest.raises(DataError, match="bad range image of lidar"):
        frame_points(frame.SerializeToString())


def test_uniform_inclination_formula():
    """Side lidars: rows at lo + (i + 0.5) / H * (hi - lo), highest first."""
    from conquer.wod.frame import inclinations

    calib = protos.LaserCalibration()
    calib.beam_inclination_min, calib.beam_inclination_max = -1.0, 0.5
    got = inclinations(calib, 3)
    np.testing.assert_allclose(got, [-1.0 + 2.5 / 3 * 1.5, -1.0 + 1.5 / 3 * 1.5, -1.0 + 0.5 / 3 * 1.5])
