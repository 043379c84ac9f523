"""The compiled range image kernel against the numpy path: same bits, same decisions, safe on bad buffers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conquer.synth import PRESETS, make_lidars, make_scene, render_frame, segment_name
from conquer.wod import protos
from conquer.wod.frame import _laser_images, decode_frame
from conquer.wod.range_image import (
    LaserCalibration,
    LaserImage,
    _geometry,
    kernel_built,
    point_cloud,
    range_image_to_points,
)


def _frame(preset: str, seed: int = 0, index: int = 2) -> protos.Frame:
    p = PRESETS[preset]
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    scene = make_scene(p, rng, name)
    record, _ = render_frame(scene, make_lidars(p), name, index, 10**15, p, rng)
    return protos.Frame.FromString(record)


def _pose(frame: protos.Frame) -> np.ndarray:
    return np.asarray(frame.pose.transform, dtype=np.float64).reshape(4, 4)


def _both(images: list[LaserImage], frame_pose: np.ndarray) -> tuple[tuple, tuple]:
    return point_cloud(images, frame_pose, kernel=True), point_cloud(images, frame_pose, kernel=False)


def _assert_same(a: tuple, b: tuple) -> None:
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_the_kernel_is_built():
    """`pip install -e .` builds conquer/wod/_point_kernel.c; without it the conversion is ~1.5x slower per frame."""
    assert kernel_built(), ("conquer.wod._point_kernel is not built, or is of another version than range_image.py "
                            "expects: install a C compiler and rerun `pip install -e .`")


@pytest.mark.parametrize("preset", ["tiny", "wod"])  # wod: real resolution, far pose, tilted lidars, TOP sweep
def test_kernel_and_numpy_give_the_same_bits(preset):
    frame = _frame(preset)
    images = list(_laser_images(frame, (1, 2)))
    kernel, numpy_path = _both(images, _pose(frame))
    _assert_same(kernel, numpy_path)
    points, nlz, lidar, ret = kernel
    assert len(points) > 1000 and 0 < nlz.sum() < len(nlz)
    assert set(np.unique(lidar)) == {1, 2, 3, 4, 5} and set(np.unique(ret)) == {1, 2}
    assert points.flags.c_contiguous and points.flags.owndata  # trimmed in place, not a view of the reserve


def _turning(li: LaserImage, frame_pose: np.ndarray) -> LaserImage:
    """``li`` with a pixel pose that turns 0.3 rad in yaw (and a little in roll, pitch) across the sweep, far
    from the world origin: the synthetic ego hardly turns within a sweep, so its rotations are ~identity."""
    h, w = li.image.shape[:2]
    col = np.linspace(0.0, 1.0, w)
    per_col = np.stack([0.02 * col, -0.01 * col, 0.3 * col, frame_pose[0, 3] + 2.0 * col, frame_pose[1, 3] - col,
                        frame_pose[2, 3] + 0.1 * col], axis=1)
    return LaserImage(li.image, li.calib, li.return_index, np.broadcast_to(per_col, (h, w, 6)).astype(np.float32))


def test_kernel_and_numpy_agree_on_a_turning_sweep():
    frame = _frame("wod")
    far = _pose(frame)
    top = _turning(_top_image(frame), far)
    kernel, numpy_path = _both([top], far)
    _assert_same(kernel, numpy_path)
    exact, _ = range_image_to_points(top.image[..., 0], top.calib.extrinsic,
                                     top.calib.row_inclinations(top.image.shape[0]), top.pixel_pose, far)
    assert np.abs(kernel[0][:, :3] - exact).max() < 1e-4  # the float32 sweep, against float64 per pixel


def test_the_default_is_the_kernel_and_decode_frame_uses_it(monkeypatch):
    frame = _frame("tiny")
    calls = []
    import conquer.wod.range_image as ri

    class Spy:
        def __init__(self, kernel):
            self.kernel = kernel

        def fill(self, *args):
            calls.append(args[1:3])
            return self.kernel.fill(*args)

        def rows_equal(self, *args):
            return self.kernel.rows_equal(*args)

    monkeypatch.setattr(ri, "_KERNEL", Spy(ri._KERNEL))
    fd = decode_frame(frame.SerializeToString())
    assert len(calls) == len(list(_laser_images(frame, (1, 2)))) and len(fd.points) > 0


def _top_image(frame: protos.Frame) -> LaserImage:
    return next(li for li in _laser_images(frame, (1,)) if li.calib.name == protos.TOP)


def test_a_pose_varying_down_a_column_takes_the_exact_path_in_both():
    frame = _frame("tiny")
    li = _top_image(frame)
    pose = li.pixel_pose.copy()
    valid = np.argwhere(li.image[1:, :, 0] > 0)[0] + (1, 0)  # a valid pixel below row 0
    pose[valid[0], valid[1], 5] += 0.01  # its z only: one column no longer holds one pose
    varied = LaserImage(li.image, li.calib, 1, pose)
    kernel, numpy_path = _both([varied], _pose(frame))
    _assert_same(kernel, numpy_path)
    exact, _ = range_image_to_points(li.image[..., 0], li.calib.extrinsic, li.calib.row_inclinations(li.image.shape[0]),
                                     pose, _pose(frame))
    np.testing.assert_array_equal(kernel[0][:, :3], exact.astype(np.float32))
    # The fast path would have used row 0's pose for that pixel: 1 cm off in z.
    fast = point_cloud([li], _pose(frame))[0]
    k = np.ravel_multi_index(tuple(valid), li.image.shape[:2])
    row = int(np.searchsorted(np.flatnonzero(li.image[..., 0].ravel() > 0), k))
    assert abs(float(kernel[0][row, 2] - fast[row, 2]) - 0.01) < 1e-3


def test_ranges_that_are_not_points():
    """Zero, negative, -0.0 and NaN ranges give no point, in both paths (the official ``range > 0``)."""
    frame = _frame("tiny")
    li = _top_image(frame)
    image = li.image.copy()
    flat = image.reshape(-1, image.shape[2])
    valid = np.flatnonzero(flat[:, 0] > 0)
    flat[valid[:4], 0] = [0.0, -1.0, -0.0, np.nan]
    kernel, numpy_path = _both([LaserImage(image, li.calib, 1, li.pixel_pose)], _pose(frame))
    _assert_same(kernel, numpy_path)
    assert len(kernel[0]) == len(valid) - 4


def test_any_memory_layout_of_the_inputs():
    """A strided view of an image (as pyarrow or a user may hand one) and a float64 image read as float32."""
    frame = _frame("tiny")
    images = list(_laser_images(frame, (1,)))
    want = point_cloud(images, _pose(frame))
    strided = [LaserImage(np.concatenate([li.image, li.image], axis=2)[..., :4], li.calib, li.return_index,
                          None if li.pixel_pose is None else np.asfortranarray(li.pixel_pose)) for li in images]
    wide = [LaserImage(li.image.astype(np.float64), li.calib, li.return_index, li.pixel_pose) for li in images]
    _assert_same(point_cloud(strided, _pose(frame)), want)
    _assert_same(point_cloud(wide, _pose(frame)), want)


def test_an_empty_frame_and_an_empty_image():
    calib = LaserCalibration(protos.FRONT, np.eye(4), None, -0.3, 0.3)
    for shape in ((0, 6, 4), (4, 0, 4)):  # no pixels at all: a damaged image, refused before converting
        with pytest.raises(ValueError, match="range image shape"):
            LaserImage(np.zeros(shape, np.float32), calib, 1).check()
    empty = LaserImage(np.zeros((4, 6, 4), np.float32), calib, 1)
    for kernel in (True, False):
        points, nlz, lidar, ret = point_cloud([], np.eye(4), kernel=kernel)
        assert points.shape == (0, 5) and nlz.shape == lidar.shape == ret.shape == (0,)
        assert point_cloud([empty], np.eye(4), kernel=kernel)[0].shape == (0, 5)


def test_the_kernel_checks_its_buffers():
    """Buffers too small for the image, or not of the sizes it says, are ValueErrors, never reads or writes
    past their ends; a full output stops the kernel where it can go on."""
    import conquer.wod._point_kernel as k

    h, w = 4, 6
    image = np.ones((h, w, 4), np.float32)
    rays, origin, none = np.ones((3, h * w), np.float32), np.zeros(3, np.float32), np.empty(0, np.float32)
    points, nlz = np.empty((h * w, 5), np.float32), np.empty(h * w, bool)
    assert k.fill(image, h, w, 4, rays, none, origin, points, nlz, 0, 0) == (h * w, h * w)
    bad = [
        (image, h + 1, w, 4, rays, none, origin, points, nlz, 0, 0),  # image smaller than h x w
        (image, h, w, 3, rays, none, origin, points, nlz, 0, 0),  # < 4 channels
        (image, h, w, 4, rays[:, :-1].copy(), none, origin, points, nlz, 0, 0),  # short rays
        (image, h, w, 4, rays, none, origin[:2].copy(), points, nlz, 0, 0),  # short origin
        (image, h, w, 4, rays, np.ones((w - 1, 3, 3), np.float32), np.zeros((w, 3), np.float32), points, nlz, 0, 0),
        (image, h, w, 4, rays, np.ones((w, 3, 3), np.float32), np.zeros((w - 1, 3), np.float32), points, nlz, 0, 0),
        (image, h, w, 4, rays, none, origin, points, nlz, h * w + 1, 0),  # start past the buffer
        (image, h, w, 4, rays, none, origin, points, nlz[:-1].copy(), 0, 0),  # nlz shorter than points
        (image, h, w, 4, rays, none, origin, points, nlz, -1, 0),
        (image, h, w, 4, rays, none, origin, points, nlz, 0, -1),
        (image, h, w, 4, rays, none, origin, points, nlz, 0, h * w + 1),  # pixel past the image
    ]
    for args in bad:
        with pytest.raises(ValueError):
            k.fill(*args)
    others = [
        (image.astype(np.float64), h, w, 4, rays, none, origin, points, nlz, 0, 0),  # not float32
        (image, h, w, 4, rays, none, origin, points, nlz.view(np.int8), 0, 0),  # nlz not bool
        (image, h, w, 4, rays, none, origin, points, points.view(bool)[: h * w], 0, 0),  # outputs overlap
        (image, h, w, 4, rays, none, origin, image, nlz, 0, 0),  # points written over the image
        (np.ones(4, np.float32), 1, 3, (2**64 + 2) // 3, np.ones(9, np.float32), none, origin, points, nlz, 0, 0),
        (image, h, w, 4, rays[:, ::2], none, origin, points, nlz, 0, 0),  # not C-contiguous
    ]
    for args in others:  # the overflow one: h * w * ch wraps to 2 floats, which fit, unless checked by division
        with pytest.raises(ValueError):
            k.fill(*args)
    with pytest.raises(ValueError):  # a read-only output
        k.fill(image, h, w, 4, rays, none, origin, np.frombuffer(bytes(points.nbytes), np.float32), nlz, 0, 0)
    # An unaligned image (as read in place from an inflated MatrixFloat) is read as it is.
    raw = np.frombuffer(b"x" + image.tobytes(), np.float32, offset=1).reshape(h, w, 4)
    assert k.fill(raw, h, w, 4, rays, none, origin, points, nlz, 0, 0) == (h * w, h * w)
    for rows in (0, 7):  # 60 bytes are not 7 rows
        with pytest.raises(ValueError):
            k.rows_equal(np.zeros((3, 5), np.float32), rows)
    assert k.rows_equal(np.zeros((3, 5), np.float32), 3)
    assert not k.rows_equal(np.eye(3, dtype=np.float32), 3)


def test_a_full_output_stops_the_kernel_and_it_goes_on():
    import conquer.wod._point_kernel as k

    frame = _frame("tiny")
    li = next(iter(_laser_images(frame, (1,))))
    h, w, ch = li.image.shape
    geometry = _geometry(li, _pose(frame), {}, k)
    args = (li.image, h, w, ch, geometry.rays.directions, geometry.rotations_buffer(), geometry.offsets)
    whole, whole_nlz = np.empty((h * w, 5), np.float32), np.empty(h * w, bool)
    n, pixel = k.fill(*args, whole, whole_nlz, 0, 0)
    assert pixel == h * w and n > 10
    small, small_nlz = np.empty((7, 5), np.float32), np.empty(7, bool)  # room for 7 points
    first, pixel = k.fill(*args, small, small_nlz, 0, 0)
    assert first == 7 and 7 <= pixel < h * w and li.image.reshape(-1, ch)[pixel, 0] > 0  # stopped at the 8th
    np.testing.assert_array_equal(small, whole[:7])
    part, part_nlz = np.empty((n, 5), np.float32), np.empty(n, bool)
    part[:7], part_nlz[:7] = small, small_nlz
    end, done = k.fill(*args, part, part_nlz, 7, pixel)
    assert (end, done) == (n, h * w)
    np.testing.assert_array_equal(part, whole[:n])
    np.testing.assert_array_equal(part_nlz, whole_nlz[:n])


def test_arrays_grown_mid_image_keep_the_points(monkeypatch):
    """Output arrays sized for far fewer points than the frame holds: grown many times, same result."""
    import conquer.wod.range_image as ri

    frame = _frame("tiny")
    images = list(_laser_images(frame, (1, 2)))
    want = point_cloud(images, _pose(frame), kernel=False)
    monkeypatch.setattr(ri._Points, "margin", 1)
    for kernel in (True, False):
        monkeypatch.setattr(ri._Points, "expected", 0)  # room for one point at first
        _assert_same(point_cloud(images, _pose(frame), kernel=kernel), want)


def test_arrays_exactly_full_at_an_image_start(monkeypatch):
    """An image whose first pixel is valid, arriving when the arrays are exactly full, grows them
    (it once made the kernel return at once with nothing done, forever)."""
    import signal

    import conquer.wod.range_image as ri

    calib = LaserCalibration(protos.FRONT, np.eye(4), None, -0.3, 0.3)
    full = np.ones((64, 64, 4), np.float32)
    first = np.zeros((8, 8, 4), np.float32)
    first[0, 0, 0] = 5.0
    images = [LaserImage(full, calib, 1), LaserImage(first, calib, 1)]
    want = point_cloud(images, np.eye(4), kernel=False)
    monkeypatch.setattr(ri._Points, "expected", 0)
    monkeypatch.setattr(ri._Points, "margin", 64 * 64)  # room for the first image's points exactly
    signal.signal(signal.SIGALRM, lambda *a: pytest.fail("point_cloud did not return"))
    signal.alarm(20)
    try:
        got = point_cloud(images, np.eye(4), kernel=True)
    finally:
        signal.alarm(0)
    _assert_same(got, want)
    assert len(got[0]) == 64 * 64 + 1


def test_a_replaced_calibration_does_not_keep_the_old_rays():
    calib = LaserCalibration(protos.FRONT, np.eye(4), None, -0.3, 0.3)
    moved = np.eye(4)
    moved[:3, 3] = (1.0, 2.0, 3.0)
    calib.rays(4, 6)
    other = dataclasses.replace(calib, extrinsic=moved)
    np.testing.assert_array_equal(other.rays(4, 6).origin, (1.0, 2.0, 3.0))
    np.testing.assert_array_equal(calib.rays(4, 6).origin, (0.0, 0.0, 0.0))


def test_a_float64_pixel_pose_is_used_as_it_is():
    """The sweep's transforms come from the pose in its own precision (a float64 pose is not rounded to
    float32 first: at 5e4 m that would move the points by millimetres)."""
    frame = _frame("wod")
    li = _turning(_top_image(frame), _pose(frame))
    exact64 = LaserImage(li.image, li.calib, 1, li.pixel_pose.astype(np.float64))  # the same values
    _assert_same(point_cloud([exact64], _pose(frame)), point_cloud([li], _pose(frame)))
    nudged = li.pixel_pose.astype(np.float64)
    nudged[..., 3] += 1e-3  # not float32-representable at 5e4 m
    moved = point_cloud([LaserImage(li.image, li.calib, 1, nudged)], _pose(frame))
    _assert_same(moved, point_cloud([LaserImage(li.image, li.calib, 1, nudged)], _pose(frame), kernel=False))
    shift = moved[0][:, :3] - point_cloud([li], _pose(frame))[0][:, :3]
    assert np.abs(np.linalg.norm(shift, axis=1) - 1e-3).max() < 2e-5
