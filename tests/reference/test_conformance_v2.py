"""WOD v2 against the official code: its schema, its v1 -> v2 extractors, its v2 reader and point conversion.

The segments lie where real WOD frames do (vehicle ~5e4 m from the world origin, tilted and
irregular calibrations: the ``wod`` preset), where the official conversion, run as it is in
float32, is itself ~1e-3..1e-2 m off. So both our readers are held to 1e-4 m against the same
official functions run in float64 (``official_v2.py points``), and the float32 path's own error
is shown beside, to prove the bound would catch a float32 shortcut.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pyarrow.parquet as pq
import pytest

from conquer.data.prepare import prepare
from conquer.synth import PRESETS, synthesize
from conquer.wod import decode_frame, read_records
from conquer.wod import v2_schema as v2
from conquer.wod.v2_reader import find_v2_segments, iter_frames
from tests.data.test_prepare_v2 import assert_same_cache
from tests.reference.conftest import run_reference
from tests.wod.test_v2_reader import write_v2

pytestmark = pytest.mark.reference

BOUND = 1e-4  # metres, against the official functions in float64


@pytest.fixture(scope="session")
def far_segments(tmp_path_factory):
    out = tmp_path_factory.mktemp("far_raw")
    tiny_far = replace(PRESETS["tiny"], world_origin=PRESETS["wod"].world_origin, calibrations="real")
    return {"tiny_far": synthesize(out / "tiny_far", 1, 2, tiny_far, seed=21)[0],
            "wod": synthesize(out / "wod", 1, 1, PRESETS["wod"], seed=5)[0]}


@pytest.fixture(scope="session")
def official(far_segments, reference_python, tmp_path_factory):
    """Per segment: (the official v2 root of it, the official float32 / float64 points of that root)."""
    base = tmp_path_factory.mktemp("official_v2")
    result = {}
    for name, seg in far_segments.items():
        root, npz = base / name / "v2", base / name / "points.npz"
        run_reference(reference_python, "official_v2.py", "write", str(seg), str(root))
        run_reference(reference_python, "official_v2.py", "points", str(root), str(npz))
        result[name] = (root, dict(np.load(npz, allow_pickle=False)))
    return result


def test_our_schema_is_the_official_one(reference_python, tmp_path):
    run_reference(reference_python, "official_v2.py", "schema", str(tmp_path / "schema.json"))
    theirs = json.loads((tmp_path / "schema.json").read_text())
    ours = {tag: [[f.name, str(f.type)] for f in schema] for tag, schema in v2.SCHEMAS.items()}
    assert ours == theirs


def _errors(ours: np.ndarray, ref: dict, i: int) -> tuple[float, float]:
    """(our max xyz error, the official float32 path's), both against the official float64 points."""
    p64, p32 = ref[f"points64_{i}"], ref[f"points32_{i}"]
    assert ours.shape == p64.shape
    np.testing.assert_array_equal(ours[:, 3:], p32[:, 3:])  # intensity, elongation
    return float(np.abs(ours[:, :3] - p64[:, :3]).max()), float(np.abs(p32[:, :3] - p64[:, :3]).max())


@pytest.mark.parametrize("name", ["tiny_far", "wod"])
def test_v2_reader_on_official_files_matches_official_float64(name, official):
    root, ref = official[name]
    (seg,) = find_v2_segments(root)
    frames = list(iter_frames(seg))
    assert len(frames) == int(ref["frames"]) > 0
    for i, fd in frames:
        ours, theirs32 = _errors(fd.points, ref, i)
        print(f"{name} frame {i}: ours {ours:.2e} m, official float32 {theirs32:.2e} m (vs official float64)")
        assert ours < BOUND < theirs32
        keep = np.isin(ref[f"types_{i}"], [1, 2, 4])
        np.testing.assert_array_equal(fd.labels["boxes"], ref[f"boxes_{i}"][keep])
        np.testing.assert_array_equal(fd.labels["label"], ref[f"types_{i}"][keep])
        np.testing.assert_array_equal(fd.labels["num_points"], ref[f"num_points_{i}"][keep])
        np.testing.assert_array_equal(fd.labels["difficulty"], ref[f"difficulty_{i}"][keep])
        assert list(fd.labels["id"]) == list(ref[f"ids_{i}"][keep])
        assert fd.timestamp_micros == int(ref[f"timestamp_{i}"])


@pytest.mark.parametrize("name", ["tiny_far", "wod"])
def test_v1_reader_matches_official_float64(name, far_segments, official):
    _, ref = official[name]
    for i, (_, record) in enumerate(read_records(far_segments[name])):
        ours, theirs32 = _errors(decode_frame(record).points, ref, i)
        assert ours < BOUND < theirs32


def test_our_v2_files_are_the_official_ones(far_segments, official, reference_python, tmp_path):
    """Our writer's files hold the tables the official extractors make, and the official reader reads them."""
    root, ref = official["tiny_far"]
    ours = tmp_path / "ours"
    write_v2([far_segments["tiny_far"]], ours)
    for tag in (*v2.REQUIRED, v2.STATS):
        (theirs_file,) = (root / tag).glob("*.parquet")
        assert pq.read_table(ours / tag / theirs_file.name).equals(pq.read_table(theirs_file)), tag
    run_reference(reference_python, "official_v2.py", "points", str(ours), str(tmp_path / "ours.npz"))
    again = dict(np.load(tmp_path / "ours.npz", allow_pickle=False))
    for key, value in ref.items():
        if not key.startswith("seconds"):
            np.testing.assert_array_equal(again[key], value, err_msg=key)


def test_prepare_from_official_v2_equals_prepare_from_v1(far_segments, official, small_cfg, tmp_path):
    v1 = tmp_path / "v1"
    v1.mkdir()
    shutil.copy(far_segments["tiny_far"], v1)
    prepare(v1, tmp_path / "from_v1", "train", small_cfg)
    prepare(official["tiny_far"][0], tmp_path / "from_v2", "train", small_cfg)
    assert_same_cache(tmp_path / "from_v1" / "train", tmp_path / "from_v2" / "train")
