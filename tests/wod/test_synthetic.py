from __future__ import annotations

import numpy as np

from conquer.wod.synth_presets import PRESETS
from conquer.wod.synthetic import segment_seed, synthesize, write_segment
from conquer.wod.tfrecord import read_records


def test_deterministic_and_worker_independent(tmp_path):
    a = synthesize(tmp_path / "a", segments=2, frames=2, preset=PRESETS["tiny"], seed=3, workers=1)
    b = synthesize(tmp_path / "b", segments=2, frames=2, preset=PRESETS["tiny"], seed=3, workers=2)
    assert [p.name for p in a] == [p.name for p in b]
    for pa, pb in zip(a, b):
        assert pa.read_bytes() == pb.read_bytes()
    c = synthesize(tmp_path / "c", segments=1, frames=2, preset=PRESETS["tiny"], seed=4)
    assert c[0].name not in {p.name for p in a}


def test_complete_segment_is_kept(tmp_path):
    seed = segment_seed(0, 0)
    path, written = write_segment(tmp_path, PRESETS["tiny"], 2, seed)
    assert written
    mtime = path.stat().st_mtime_ns
    again, written = write_segment(tmp_path, PRESETS["tiny"], 2, seed)
    assert again == path and not written and path.stat().st_mtime_ns == mtime
    # A different frame count rewrites it.
    _, written = write_segment(tmp_path, PRESETS["tiny"], 3, seed)
    assert written and len(list(read_records(path))) == 3


def test_objects_move_between_frames(tiny_segments):
    from conquer.wod import frame_labels

    frames = [frame_labels(r) for _, r in read_records(tiny_segments[0])]
    ids0 = list(frames[0]["id"])
    ids2 = list(frames[2]["id"])
    assert ids0 == ids2
    speed = np.hypot(*frames[0]["speed"].T)
    moving = speed > 0.5
    assert moving.any()
    shift = np.hypot(*(frames[2]["boxes"][:, :2] - frames[0]["boxes"][:, :2]).T)
    # Box positions are in the (moving) ego frame, so even parked objects shift; moving
    # ones shift by a different amount than the parked ones.
    assert np.ptp(shift) > 0.1
