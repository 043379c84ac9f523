from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE
from conquer.errors import ConquerError
from conquer.ops.boxes import points_in_boxes_mask
from conquer.synth import (
    PRESETS,
    lane_heading,
    make_lidars,
    make_scene,
    object_surfaces,
    render_frame,
    segment_name,
    segment_seed,
    synthesize,
    write_segment,
)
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


def _render(preset_name: str, seed: int, turn: float = 0.0, index: int = 5) -> dict:
    """Truth of frame ``index`` of a scene, every object's heading turned by ``turn``."""
    preset = PRESETS[preset_name]
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    scene = make_scene(preset, rng, name)
    scene = dataclasses.replace(scene, heading=scene.heading + turn)
    _, truth = render_frame(scene, make_lidars(preset), name, index, 10**15, preset, np.random.default_rng(7))
    return truth


def _moved_fraction(a: dict, b: dict, kind: int) -> float:
    """Fraction of a's hits on objects of ``kind`` farther than 0.1 m from every b hit on the same object."""
    far = total = 0
    for row in np.flatnonzero(a["type"] == kind):
        pa = a["hit_points"][a["hit_label"] == row]
        pb = b["hit_points"][b["hit_label"] == row]
        total += len(pa)
        if len(pa) and len(pb):
            far += int((np.linalg.norm(pa[:, None] - pb[None], axis=-1).min(axis=1) > 0.1).sum())
        else:
            far += len(pa)
    assert total > 100
    return far / total


def test_turning_by_pi_moves_the_points_of_objects_with_a_front():
    """On ``oriented`` a Vehicle or Cyclist seen from the back differs from the front; on
    ``demo`` (plain boxes) turning every object by pi leaves the frame's points as they were."""
    a, b = _render("oriented", 3), _render("oriented", 3, turn=np.pi)
    assert _moved_fraction(a, b, TYPE_VEHICLE) > 0.15  # measured 0.29
    assert _moved_fraction(a, b, TYPE_CYCLIST) > 0.5  # measured 0.93
    vehicles = a["type"] == TYPE_VEHICLE
    assert np.mean(a["num_points"][vehicles] != b["num_points"][vehicles]) > 0.3  # measured 0.62

    a, b = _render("demo", 3), _render("demo", 3, turn=np.pi)
    assert _moved_fraction(a, b, TYPE_VEHICLE) == 0.0 and _moved_fraction(a, b, TYPE_CYCLIST) == 0.0
    np.testing.assert_allclose(a["hit_points"], b["hit_points"], atol=1e-6)


#: Where each class's points stand taller: the back half (a Vehicle's cabin, a Pedestrian's
#: torso) or the front half (a Cyclist's rider).
_TALLER_HALF = {TYPE_VEHICLE: -1, TYPE_PEDESTRIAN: -1, TYPE_CYCLIST: 1}


def _front_read_from_points(preset_name: str, turn: float = 0.0) -> dict[int, float]:
    """Per class, the fraction of objects (3+ points in each half) whose front the points
    alone tell: the half where they stand taller, on the class's side, with every label box
    turned by ``turn``. Frame 0 of scenes 0..3."""
    preset = PRESETS[preset_name]
    right: dict[int, list[bool]] = {t: [] for t in _TALLER_HALF}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        name = segment_name(rng)
        scene = make_scene(preset, rng, name)
        _, truth = render_frame(scene, make_lidars(preset), name, 0, 10**15, preset, np.random.default_rng(7))
        for row in np.flatnonzero(np.isin(truth["type"], list(_TALLER_HALF))):  # objects (a few dozen)
            pts, box = truth["hit_points"][truth["hit_label"] == row], truth["boxes"][row]
            heading = box[6] + turn
            along = (pts[:, 0] - box[0]) * np.cos(heading) + (pts[:, 1] - box[1]) * np.sin(heading)
            if (along > 0).sum() >= 3 and (along < 0).sum() >= 3:
                taller = np.sign(pts[along > 0, 2].mean() - pts[along < 0, 2].mean())
                right[int(truth["type"][row])].append(taller == _TALLER_HALF[int(truth["type"][row])])
    assert all(len(v) >= 8 for v in right.values())
    return {t: float(np.mean(v)) for t, v in right.items()}


def test_every_class_of_fronts_shows_its_front():
    """On ``fronts`` every class's points tell its front from its back, and a box turned by
    pi reads as turned; on ``oriented`` Pedestrians are plain boxes (a coin toss), on
    ``demo`` every class is."""
    read = _front_read_from_points("fronts")
    turned = _front_read_from_points("fronts", turn=np.pi)
    # Measured: Vehicle 0.94, Pedestrian 0.85, Cyclist 1.0 (a crude read: few points per half).
    for kind in _TALLER_HALF:
        assert read[kind] >= 0.8 and turned[kind] <= 0.2, (kind, read, turned)
    oriented = _front_read_from_points("oriented")
    assert oriented[TYPE_VEHICLE] >= 0.85 and oriented[TYPE_CYCLIST] >= 0.85
    assert 0.2 < oriented[TYPE_PEDESTRIAN] < 0.8
    assert 0.25 < _front_read_from_points("demo")[TYPE_VEHICLE] < 0.75


@pytest.mark.parametrize("preset", ["tiny", "demo", "oriented", "fronts"])
def test_every_hit_is_in_its_own_label_box_only(preset):
    """num_lidar_points_in_box counts exactly the points that hit the object (all its parts)."""
    truth = _render(preset, 1, index=2)
    inside = points_in_boxes_mask(truth["hit_points"], truth["boxes"])  # [N, B]
    own = truth["hit_label"]
    on = np.flatnonzero(own >= 0)
    assert len(on) > 300
    assert inside[on, own[on]].all()
    inside[on, own[on]] = False
    assert not inside.any()  # ground, clutter and other objects' points are in no other box
    np.testing.assert_array_equal(np.bincount(own[on], minlength=len(truth["boxes"])), truth["num_points"])


def test_parts_fill_the_object_box():
    """The parts' union spans each object's length, width and height; boxes are the objects."""
    kind = np.array([TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_SIGN, 0])
    dims = np.array([[4.5, 1.9, 1.6], [0.6, 0.6, 1.7], [1.8, 0.6, 1.7], [0.3, 0.3, 3.0], [12.0, 0.4, 3.0]])
    boxes = object_surfaces(kind, dims, "boxes")
    np.testing.assert_array_equal(boxes.owner, np.arange(5))
    assert not boxes.offset.any() and boxes.dims is dims
    parts = object_surfaces(kind, dims, "parts")
    np.testing.assert_array_equal(parts.owner, [0, 0, 1, 2, 2, 3, 4])
    lo = np.full((5, 3), np.inf)
    hi = np.full((5, 3), -np.inf)
    np.minimum.at(lo, parts.owner, parts.offset - parts.dims / 2)
    np.maximum.at(hi, parts.owner, parts.offset + parts.dims / 2)
    np.testing.assert_allclose(lo, -dims / 2, atol=1e-12)
    np.testing.assert_allclose(hi, dims / 2, atol=1e-12)
    # Vehicle: the cabin is set back, so the bonnet in front of it is longer than the boot.
    cabin_lo, cabin_hi = parts.offset[1, 0] - parts.dims[1, 0] / 2, parts.offset[1, 0] + parts.dims[1, 0] / 2
    assert dims[0, 0] / 2 - cabin_hi > 2 * (cabin_lo + dims[0, 0] / 2)
    # Cyclist: the rider is over the front half.
    assert parts.offset[4, 0] > 0 and parts.dims[4, 2] == dims[2, 2]
    # "bodies": the Pedestrian too, a full-height torso at the back, a lower leg ahead of it.
    bodies = object_surfaces(kind, dims, "bodies")
    np.testing.assert_array_equal(bodies.owner, [0, 0, 1, 1, 2, 2, 3, 4])
    lo, hi = np.full((5, 3), np.inf), np.full((5, 3), -np.inf)
    np.minimum.at(lo, bodies.owner, bodies.offset - bodies.dims / 2)
    np.maximum.at(hi, bodies.owner, bodies.offset + bodies.dims / 2)
    np.testing.assert_allclose(lo, -dims / 2, atol=1e-12)
    np.testing.assert_allclose(hi, dims / 2, atol=1e-12)
    torso, leg = bodies.offset[2], bodies.offset[3]
    assert torso[0] < 0 < leg[0] and bodies.dims[2, 2] == dims[1, 2] and bodies.dims[3, 2] < dims[1, 2] / 1.5


def _lane_check(preset_name: str) -> tuple[np.ndarray, np.ndarray]:
    """cos(heading - lane direction) of moving, cos(heading - road axis) of parked
    Vehicles and Cyclists, over 20 scenes."""
    moving, parked = [], []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        scene = make_scene(PRESETS[preset_name], rng, segment_name(rng))
        road = scene.ego_start[2]
        sel = np.isin(scene.kind, (TYPE_VEHICLE, TYPE_CYCLIST))
        speed = np.hypot(*scene.velocity[sel].T)
        heading = scene.heading[sel]
        lane = lane_heading(road, scene.center[sel, :2])
        moving += list(np.cos(heading - lane)[speed > 0])
        parked += list(np.cos(heading - road)[speed == 0])
    return np.array(moving), np.array(parked)


def test_lane_traffic_headings():
    moving, parked = _lane_check("oriented")
    assert len(moving) > 50 and len(parked) > 50
    assert np.all(moving > 0.9)  # along its side's lane direction
    aligned = np.abs(parked) > 0.9
    assert aligned.mean() > 0.7  # the rest are parking-lot style, any heading
    assert (parked > 0.9).sum() > 10 and (parked < -0.9).sum() > 10  # parked either way
    # demo's traffic ignores the lanes: moving objects drive either way along the road.
    moving, _ = _lane_check("demo")
    assert np.mean(moving < -0.9) > 0.2


def test_lane_heading_sides():
    road = 0.3
    ahead = np.array([np.cos(road), np.sin(road)])
    left = np.array([-np.sin(road), np.cos(road)])
    xy = np.stack([10 * ahead - 3 * left, 10 * ahead + 3 * left, -20 * ahead - 5 * left])
    np.testing.assert_allclose(lane_heading(road, xy), [road, road + np.pi, road])


@pytest.mark.parametrize("field", ["shapes", "traffic"])
def test_unknown_shapes_or_traffic_is_a_clear_error(field):
    with pytest.raises(ConquerError, match=f"unknown {field} 'blobs'"):
        dataclasses.replace(PRESETS["demo"], **{field: "blobs"})
    with pytest.raises(ValueError, match="unknown shapes 'blobs'"):
        object_surfaces(np.array([TYPE_VEHICLE]), np.ones((1, 3)), "blobs")
