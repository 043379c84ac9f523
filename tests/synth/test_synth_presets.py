"""Pins every synthetic preset, so later work cannot make the data easier to hit a target.

If a value here has to change, add a new preset instead and leave these as they are.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_VEHICLE
from conquer.synth import PRESETS, make_lidars, make_scene, render_frame, segment_name
from conquer.wod.frame import frame_labels, frame_points

PINNED = {
    "tiny": dict(
        top_rows=16, top_cols=256, side_rows=8, side_cols=64, scene_radius=30.0, min_distance=4.0,
        vehicles=(3, 5), pedestrians=(3, 5), cyclists=(1, 2), max_group_size=3, poles=3, signs=1, walls=1,
        moving_fraction=0.5, ego_speed=5.0, range_noise=0.01, second_return_prob=0.3, nlz_size=6.0,
        shapes="boxes", traffic="random", world_origin=(0.0, 0.0, 0.0), calibrations="simple",
    ),
    "demo": dict(
        top_rows=64, top_cols=1024, side_rows=32, side_cols=128, scene_radius=40.0, min_distance=4.0,
        vehicles=(6, 10), pedestrians=(6, 12), cyclists=(2, 4), max_group_size=4, poles=8, signs=2, walls=2,
        moving_fraction=0.5, ego_speed=5.0, range_noise=0.01, second_return_prob=0.2, nlz_size=8.0,
        shapes="boxes", traffic="random", world_origin=(0.0, 0.0, 0.0), calibrations="simple",
    ),
    "full": dict(
        top_rows=64, top_cols=2650, side_rows=200, side_cols=600, scene_radius=75.0, min_distance=4.0,
        vehicles=(30, 45), pedestrians=(15, 30), cyclists=(2, 5), max_group_size=6, poles=25, signs=6, walls=6,
        moving_fraction=0.5, ego_speed=8.0, range_noise=0.01, second_return_prob=0.2, nlz_size=10.0,
        shapes="boxes", traffic="random", world_origin=(0.0, 0.0, 0.0), calibrations="simple",
    ),
    "oriented": dict(
        top_rows=64, top_cols=1024, side_rows=32, side_cols=128, scene_radius=40.0, min_distance=4.0,
        vehicles=(6, 10), pedestrians=(6, 12), cyclists=(2, 4), max_group_size=4, poles=8, signs=2, walls=2,
        moving_fraction=0.5, ego_speed=5.0, range_noise=0.01, second_return_prob=0.2, nlz_size=8.0,
        shapes="parts", traffic="lanes", world_origin=(0.0, 0.0, 0.0), calibrations="simple",
    ),
    "fronts": dict(
        top_rows=64, top_cols=1024, side_rows=32, side_cols=128, scene_radius=40.0, min_distance=4.0,
        vehicles=(6, 10), pedestrians=(6, 12), cyclists=(2, 4), max_group_size=4, poles=8, signs=2, walls=2,
        moving_fraction=0.5, ego_speed=5.0, range_noise=0.01, second_return_prob=0.2, nlz_size=8.0,
        shapes="bodies", traffic="lanes", world_origin=(0.0, 0.0, 0.0), calibrations="simple",
    ),
    "wod": dict(
        top_rows=64, top_cols=2650, side_rows=200, side_cols=600, scene_radius=75.0, min_distance=4.0,
        vehicles=(30, 45), pedestrians=(15, 30), cyclists=(2, 5), max_group_size=6, poles=25, signs=6, walls=6,
        moving_fraction=0.5, ego_speed=8.0, range_noise=0.01, second_return_prob=0.2, nlz_size=10.0,
        shapes="boxes", traffic="random", world_origin=(-48213.7, 31877.2, 121.4), calibrations="real",
    ),
}

# Measured object counts per segment (mean over seeds 0..19) and, for the rendered
# presets, median lidar points per object and the LEVEL_2 fraction (seeds 0..3, frame 0).
MEASURED = {
    "tiny": {"counts": (4.25, 4.05, 1.55)},
    "demo": {"counts": (8.2, 8.55, 2.75), "median_points": (225.0, 28.5, 87.5), "level2": 0.053},
    "full": {"counts": (38.2, 20.9, 3.8)},
    # demo's counts up to sampling (lanes draw a moving object's speed before its heading,
    # so the layouts differ). Fewer points per Vehicle and Cyclist: above the bonnet and
    # boot and beside the bike is empty now (same layouts drawn as boxes: mean 416 / 165
    # points per Vehicle / Cyclist, as parts 338 / 129; demo 503 / 156).
    "oriented": {"counts": (8.2, 9.25, 3.15), "median_points": (179.0, 43.0, 66.0), "level2": 0.045},
    # oriented's scenes exactly; fewer points per Pedestrian (ahead of the torso, above the leg is empty).
    "fronts": {"counts": (8.2, 9.25, 3.15), "median_points": (179.0, 38.0, 66.0), "level2": 0.045},
    # full's scenes exactly (the world origin and calibrations draw nothing from a segment's rng).
    "wod": {"counts": (38.2, 20.9, 3.8)},
}


def test_presets_are_pinned():
    assert set(PRESETS) == set(PINNED)
    for name, values in PINNED.items():
        got = PRESETS[name].to_dict()
        got.pop("name"), got.pop("description")
        assert got == values, f"preset {name!r} changed: add a new preset instead"


@pytest.mark.parametrize("name", list(PINNED))
def test_scene_statistics(name):
    preset = PRESETS[name]
    counts = np.zeros(3)
    for seed in range(20):
        rng = np.random.default_rng(seed)
        scene = make_scene(preset, rng, segment_name(rng))
        per = [(scene.kind == t).sum() for t in (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST)]
        for n, (lo, hi) in zip(per, (preset.vehicles, preset.pedestrians, preset.cyclists)):
            assert n <= hi and n >= lo - 1  # placement may rarely fail for one object
        counts += per
        # Objects inside the scene annulus.
        dist = np.hypot(scene.center[:, 0], scene.center[:, 1])
        assert np.all((dist >= preset.min_distance - 1e-9) & (dist <= preset.scene_radius + 1e-9))
    np.testing.assert_allclose(counts / 20, MEASURED[name]["counts"], rtol=0.05)


def test_sensor_resolution():
    for name, preset in PRESETS.items():
        lidars = make_lidars(preset)
        assert [(l.rows, l.cols) for l in lidars] == [(preset.top_rows, preset.top_cols)] + [
            (preset.side_rows, preset.side_cols)
        ] * 4
        incl = lidars[0].beam_inclinations
        gaps = np.diff(incl)
        assert np.all(gaps > 0) and gaps.max() > 1.5 * gaps.min()  # TOP beams non-uniform


def test_oriented_is_demo_with_parts_and_lanes():
    demo, oriented = PRESETS["demo"].to_dict(), PRESETS["oriented"].to_dict()
    for key in ("name", "description", "shapes", "traffic"):
        demo.pop(key), oriented.pop(key)
    assert oriented == demo
    assert PRESETS["oriented"].shapes == "parts" and PRESETS["oriented"].traffic == "lanes"


def test_wod_is_full_far_away_with_real_calibrations():
    full, wod = PRESETS["full"].to_dict(), PRESETS["wod"].to_dict()
    for key in ("name", "description", "world_origin", "calibrations"):
        full.pop(key), wod.pop(key)
    assert wod == full
    assert PRESETS["wod"].calibrations == "real"
    assert 4e4 < np.hypot(*PRESETS["wod"].world_origin[:2]) < 7e4  # WOD's poses lie ~5e4 m out
    for seed in range(3):  # same seed, same scene
        a, b = (np.random.default_rng(seed) for _ in range(2))
        sa, sb = make_scene(PRESETS["full"], a, segment_name(a)), make_scene(PRESETS["wod"], b, segment_name(b))
        np.testing.assert_array_equal(sa.center, sb.center)
        np.testing.assert_array_equal(sa.nlz, sb.nlz)


def test_fronts_is_oriented_with_pedestrian_bodies():
    oriented, fronts = PRESETS["oriented"].to_dict(), PRESETS["fronts"].to_dict()
    for key in ("name", "description", "shapes"):
        oriented.pop(key), fronts.pop(key)
    assert fronts == oriented
    assert PRESETS["fronts"].shapes == "bodies"


@pytest.mark.parametrize("preset_name", ["demo", "oriented", "fronts"])
def test_rendered_statistics(preset_name):
    preset = PRESETS[preset_name]
    points = {TYPE_VEHICLE: [], TYPE_PEDESTRIAN: [], TYPE_CYCLIST: []}
    level2 = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        name = segment_name(rng)
        scene = make_scene(preset, rng, name)
        record, _ = render_frame(scene, make_lidars(preset), name, 0, 10**15, preset, rng)
        labels = frame_labels(record)
        for t in points:
            points[t] += list(labels["num_points"][labels["label"] == t])
        level2 += list(labels["difficulty"] == 2)
        assert 40_000 < len(frame_points(record)) < 70_000
    medians = [np.median(points[t]) for t in (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST)]
    np.testing.assert_allclose(medians, MEASURED[preset_name]["median_points"], rtol=0.1)
    assert abs(np.mean(level2) - MEASURED[preset_name]["level2"]) < 0.03


def test_demo_heading_is_known_only_up_to_pi():
    """Turning every object by pi leaves a demo frame's points unchanged (objects are
    plain boxes of one intensity), and the generator draws headings pi-symmetrically
    (road axis +/- pi, uniform otherwise). So no detector can tell a heading from its
    reverse: on average half its true positives are flipped (APH weight 0), which caps
    mAPH at about mAP / 2 on the box presets (as the demo's training runs measured);
    ``oriented`` has objects with a front (see tests/synth/test_synthetic.py)."""
    preset = PRESETS["demo"]
    rng = np.random.default_rng(3)
    name = segment_name(rng)
    scene = make_scene(preset, rng, name)
    turned = dataclasses.replace(scene, heading=scene.heading + np.pi)
    lidars = make_lidars(preset)
    _, a = render_frame(scene, lidars, name, 5, 10**15, preset, np.random.default_rng(7))
    _, b = render_frame(turned, lidars, name, 5, 10**15, preset, np.random.default_rng(7))
    assert len(a["hit_points"]) > 40_000
    np.testing.assert_allclose(a["hit_points"], b["hit_points"], atol=1e-6)
    np.testing.assert_array_equal(a["num_points"], b["num_points"])
    turn = np.angle(np.exp(1j * (b["boxes"][:, 6] - a["boxes"][:, 6])))
    np.testing.assert_allclose(np.abs(turn), np.pi, atol=1e-9)
