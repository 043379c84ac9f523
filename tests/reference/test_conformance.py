"""Conformance with the official waymo-open-dataset code (run in the reference environment)."""

from __future__ import annotations

import numpy as np
import pytest

from conquer.synth import PRESETS, synthesize
from conquer.wod import decode_frame, read_records
from tests.reference.conftest import run_reference

pytestmark = pytest.mark.reference


@pytest.fixture(scope="session")
def segments(tmp_path_factory, demo_segment, tiny_segments):
    # One segment at the real WOD sensor resolution too (TOP 64 x 2650, sides 200 x 600).
    full = synthesize(tmp_path_factory.mktemp("full_raw"), 1, 1, PRESETS["full"], seed=5)[0]
    return {"demo": demo_segment, "tiny": tiny_segments[0], "full": full}


@pytest.fixture(scope="session")
def official(segments, reference_python, tmp_path_factory):
    out = tmp_path_factory.mktemp("official")
    result = {}
    for name, seg in segments.items():
        npz = out / f"{name}.npz"
        run_reference(reference_python, "official_convert.py", str(seg), str(npz))
        result[name] = dict(np.load(npz, allow_pickle=False))
    return result


@pytest.mark.parametrize("name", ["tiny", "demo", "full"])
def test_points_match_official_conversion(name, segments, official):
    ref = official[name]
    n = 0
    for i, (_, record) in enumerate(read_records(segments[name])):
        ours = decode_frame(record, returns=(1, 2)).points
        theirs = ref[f"points_{i}"]
        assert ours.shape == theirs.shape
        assert np.abs(ours[:, :3] - theirs[:, :3]).max() < 1e-4  # metres (near the origin: float32 is exact enough)
        np.testing.assert_array_equal(ours[:, 3:], theirs[:, 3:])  # intensity, elongation
        n += 1
    assert n == int(ref["frames"]) > 0


@pytest.mark.parametrize("name", ["tiny", "demo"])
def test_labels_match_official_parse(name, segments, official):
    ref = official[name]
    for i, (_, record) in enumerate(read_records(segments[name])):
        fd = decode_frame(record)
        keep = np.isin(ref[f"types_{i}"], [1, 2, 4])
        np.testing.assert_allclose(fd.labels["boxes"], ref[f"boxes_{i}"][keep], atol=1e-12)
        np.testing.assert_array_equal(fd.labels["label"], ref[f"types_{i}"][keep])
        np.testing.assert_array_equal(fd.labels["num_points"], ref[f"num_points_{i}"][keep])
        np.testing.assert_array_equal(fd.labels["difficulty"], ref[f"difficulty_{i}"][keep])
        assert list(fd.labels["id"]) == [str(x) for x in ref[f"ids_{i}"][keep]]
        assert fd.timestamp_micros == int(ref[f"timestamp_{i}"])
        assert fd.segment == str(ref["context_name"])


def test_reads_frames_written_by_official_tools(segments, reference_python, tmp_path):
    """Frames re-encoded by the official protos + TF's TFRecordWriter, with camera fields we do not define."""
    src = segments["tiny"]
    dst = tmp_path / "rewritten.tfrecord"
    run_reference(reference_python, "official_rewrite.py", str(src), str(dst))
    original = [decode_frame(r) for _, r in read_records(src)]
    rewritten = [decode_frame(r) for _, r in read_records(dst)]
    assert len(original) == len(rewritten) == 3
    for a, b in zip(original, rewritten):
        assert a.frame_id == b.frame_id
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.labels["boxes"], b.labels["boxes"])
