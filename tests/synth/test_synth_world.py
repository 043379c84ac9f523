"""Synthetic frames at real WOD poses: a far ``world_origin`` and "real" calibrations (the ``wod`` preset).

Real WOD poses lie ~5e4 m from the world origin and real calibrations are tilted and irregular:
these are the frames where a float32 shortcut in a point conversion shows. The scene is built
and ray cast in its own frame, so only what a frame stores in world coordinates may change.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest

from conquer.errors import ConquerError
from conquer.synth import PRESETS, make_lidars, make_scene, render_frame, segment_name, segment_seed, write_segment
from conquer.wod import decode_frame, protos
from conquer.wod.tfrecord import read_records
from conquer_cli.app import main

FAR = PRESETS["wod"].world_origin


def _frame(preset, seed: int, index: int = 3) -> tuple[bytes, dict]:
    """Frame ``index`` of the segment of ``seed`` (serialized, truth)."""
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    scene = make_scene(preset, rng, name)
    return render_frame(scene, make_lidars(preset), name, index, 10**15, preset, rng)


def _half_step(origin) -> np.ndarray:
    """Half a float32 step [3] of pixel pose x, y, z within 100 m of ``origin`` (the rounding of each)."""
    return np.spacing(np.float32(np.abs(np.asarray(origin)) + 100.0)).astype(np.float64) / 2


def _top_pose_bound(origin) -> float:
    """Largest move of a TOP point that the float32 pixel pose at ``origin`` explains.

    The stored pose translation is float32(local + origin) instead of float32(local): each
    coordinate is off by at most half a float32 step there (rotations do not change with the
    origin and move no length), so a point moves by at most |half steps| -- 2.18 mm at the
    wod origin (x steps 3.9 mm above 32768 m, y 2.0 mm, z 15 um) -- plus the float32 rounding
    of the scene-frame pose and of the points read back (< 2e-5 m within 75 m).
    """
    return float(np.linalg.norm(_half_step(origin))) + 2e-5


def _rpy_deg(rot: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in degrees of a rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    return np.rad2deg([np.arctan2(rot[2, 1], rot[2, 2]), -np.arcsin(rot[2, 0]), np.arctan2(rot[1, 0], rot[0, 0])])


def _top_pixel_pose(frame: protos.Frame) -> np.ndarray:
    """The TOP range image pose [H, W, 6] float32 as stored."""
    laser = next(laser for laser in frame.lasers if laser.name == protos.TOP)
    m = protos.MatrixFloat.FromString(zlib.decompress(laser.ri_return1.range_image_pose_compressed))
    return np.asarray(m.data, dtype=np.float32).reshape(list(m.shape.dims))


@pytest.mark.parametrize("base", ["tiny", "wod"])
def test_far_origin_changes_points_only_by_the_float32_pose_rounding(base):
    far = PRESETS["wod"] if base == "wod" else dataclasses.replace(PRESETS[base], world_origin=FAR, calibrations="real")
    near = dataclasses.replace(far, world_origin=(0.0, 0.0, 0.0))
    (rec_far, truth_far), (rec_near, truth_near) = _frame(far, 5), _frame(near, 5)
    a, b = decode_frame(rec_far), decode_frame(rec_near)
    # Where the scene lies does not change its ray cast: same hits, pixels, labels.
    np.testing.assert_array_equal(truth_far["hit_points"], truth_near["hit_points"])
    np.testing.assert_allclose(b.points[:, :3], truth_near["hit_points"], rtol=0, atol=1e-5)  # real calibrations
    for key in ("nlz", "lidar", "return_index"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    np.testing.assert_array_equal(a.points[:, 3:], b.points[:, 3:])
    assert a.labels.keys() == b.labels.keys() and len(a.labels["boxes"]) > 0
    for key in a.labels:
        np.testing.assert_array_equal(a.labels[key], b.labels[key])
    np.testing.assert_array_equal(a.pose[:3, :3], b.pose[:3, :3])
    np.testing.assert_allclose(a.pose[:3, 3], b.pose[:3, 3] + FAR, rtol=0, atol=1e-9)
    top = a.lidar == protos.TOP
    assert top.any() and (~top).any()
    # Side lidars use no pixel pose.
    assert np.abs(a.points[~top, :3] - b.points[~top, :3]).max() <= 1e-6
    # TOP points move by the pose rounding, no more -- and it shows (measured: 2.18 mm on wod).
    moved = np.linalg.norm(a.points[top, :3].astype(np.float64) - b.points[top, :3], axis=1)
    assert 1e-4 < moved.max() <= _top_pose_bound(FAR)


def test_far_origin_shifts_pixel_pose_and_no_label_zone_only(tmp_path):
    near = PRESETS["tiny"]
    far = dataclasses.replace(near, world_origin=FAR)
    paths = [write_segment(tmp_path / str(i), p, 2, seed=2)[0] for i, p in enumerate((far, near))]
    fa, fb = (protos.Frame.FromString(list(read_records(path))[1][1]) for path in paths)
    for axis in ("x", "y"):
        got, local = (np.array(getattr(f.no_label_zones[0], axis)) for f in (fa, fb))
        np.testing.assert_allclose(got, local + FAR["xy".index(axis)], rtol=0, atol=1e-9)
    pa, pb = _top_pixel_pose(fa), _top_pixel_pose(fb)
    np.testing.assert_array_equal(pa[..., :3], pb[..., :3])  # roll, pitch, yaw
    off = np.abs(pa[..., 3:].astype(np.float64) - FAR - pb[..., 3:])
    assert np.all(off <= _half_step(FAR) + 1e-5)
    # Nothing else is in world coordinates: stats, calibrations and range images are the same.
    assert fa.context.stats == fb.context.stats and len(fa.context.stats.laser_object_counts) == 4
    assert list(fa.context.laser_calibrations) == list(fb.context.laser_calibrations)
    for la, lb in zip(fa.lasers, fb.lasers):
        assert la.ri_return1.range_image_compressed == lb.ri_return1.range_image_compressed
        assert la.ri_return2.range_image_compressed == lb.ri_return2.range_image_compressed


def test_real_calibrations_are_irregular_and_tilted():
    simple, real = make_lidars(PRESETS["full"]), make_lidars(PRESETS["wod"])
    incl, smooth = real[0].beam_inclinations, simple[0].beam_inclinations
    gaps = np.diff(incl)
    assert len(incl) == 64 and np.all(gaps > 0)
    np.testing.assert_allclose(np.rad2deg([incl[0], incl[-1]]), [-17.6, 2.4], atol=1e-9)
    second = np.diff(gaps)  # not constant, and not a smooth curve (whose second differences keep one sign)
    assert (second > 0).any() and (second < 0).any()
    assert np.all(np.diff(smooth, n=2) <= 0)
    assert 0 < np.abs(incl - smooth).max() < np.diff(smooth).max()  # small per-beam offsets
    for r, s in zip(real, simple):
        rot = r.extrinsic[:3, :3]
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), rtol=0, atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        np.testing.assert_array_equal(r.extrinsic[3], [0, 0, 0, 1])
        np.testing.assert_array_equal(r.extrinsic[:3, 3], s.extrinsic[:3, 3])  # same mounting positions
        roll, pitch, yaw = _rpy_deg(rot)
        assert 0.1 <= abs(roll) <= 2.5 and 0.1 <= abs(pitch) <= 2.5
        if r.name == protos.TOP:
            assert -2.0 < yaw < -1.0  # WOD's TOP is yawed by ~ -1.5 degrees
        else:  # side lidars: their mounting yaw, uniform inclinations as in real WOD
            assert yaw == pytest.approx(_rpy_deg(s.extrinsic[:3, :3])[2], abs=1e-9)
            assert r.beam_inclinations is None
            assert (r.inclination_min, r.inclination_max) == (s.inclination_min, s.inclination_max)
            np.testing.assert_allclose(_rpy_deg(s.extrinsic[:3, :3])[:2], 0.0, atol=1e-12)  # "simple": level
    # Written as such into every frame.
    frame = protos.Frame.FromString(_frame(dataclasses.replace(PRESETS["tiny"], calibrations="real"), 1, 0)[0])
    tiny = make_lidars(dataclasses.replace(PRESETS["tiny"], calibrations="real"))
    for calib, lidar in zip(sorted(frame.context.laser_calibrations, key=lambda c: c.name), tiny):
        np.testing.assert_array_equal(np.reshape(calib.extrinsic.transform, (4, 4)), lidar.extrinsic)
        want = [] if lidar.beam_inclinations is None else lidar.beam_inclinations
        np.testing.assert_array_equal(list(calib.beam_inclinations), want)


def test_new_fields_are_checked():
    with pytest.raises(ConquerError, match="unknown calibrations 'fancy'"):
        dataclasses.replace(PRESETS["tiny"], calibrations="fancy")
    for bad in ((1.0, 2.0), (0.0, float("nan"), 0.0), "far", None, (1.0, 2.0, 3.0, 4.0)):
        with pytest.raises(ConquerError, match="world_origin must be 3 finite numbers"):
            dataclasses.replace(PRESETS["tiny"], world_origin=bad)
    assert dataclasses.replace(PRESETS["tiny"], world_origin=[1, 2, np.float32(3)]).world_origin == (1.0, 2.0, 3.0)


def test_cli_overrides_the_preset(tmp_path, capsys):
    with pytest.raises(SystemExit) as done:
        main(["-q", "synth", str(tmp_path / "cli"), "--segments", "1", "--frames", "1", "--preset", "tiny",
              "--workers", "1", "--world-origin", "far", "--calibrations", "real"])
    assert done.value.code == 0
    want = dataclasses.replace(PRESETS["tiny"], world_origin=FAR, calibrations="real")
    path, _ = write_segment(tmp_path / "lib", want, 1, segment_seed(0, 0))
    [(_, got)] = [(p.name, p.read_bytes()) for p in (tmp_path / "cli").iterdir()]
    assert got == path.read_bytes()
    assert decode_frame(next(iter(read_records(path)))[1]).pose[0, 3] < -4e4
    for option, value, message in (
        ("--world-origin", "1,2", "must be X,Y,Z"),
        ("--world-origin", "1,x,3", "must be X,Y,Z"),
        ("--world-origin", "inf,0,0", "must be X,Y,Z"),
        ("--calibrations", "fancy", "must be simple or real"),
    ):
        with pytest.raises(SystemExit) as done:
            main(["synth", str(tmp_path / "bad"), "--segments", "1", "--frames", "1", option, value])
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert done.value.code == 2 and len(err) == 1 and option in err[0] and message in err[0], err
    assert not (tmp_path / "bad").exists()
