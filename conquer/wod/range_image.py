"""Range images -> lidar points, the conversion both WOD readers (v1 Frames, v2 parquet) share.

It reproduces the official ``convert_range_image_to_point_cloud`` of ``frame_utils`` (v1)
and ``v2.perception.utils.lidar_utils`` (v2), conformance-tested against both: per row an
inclination (TOP: the calibration's non-uniform ``beam_inclinations``; side lidars: uniform
between min and max), per column the azimuth ``((W - j - 0.5) / W * 2 - 1) * pi -
atan2(E[1,0], E[0,0])``, the lidar extrinsic ``E``, and for TOP the per-pixel vehicle pose
that undoes the ego motion during the sweep.

:func:`point_cloud` is the fast path both readers use: cached per-pixel rays and, for TOP, the
sweep's motion relative to the frame pose, in float32 (:mod:`conquer.wod.rays` says why that
is exact enough: ~1e-5 m), run by the compiled kernel ``_point_kernel.c`` where it is built and by
numpy otherwise, to the same bits. :func:`range_image_to_points` is the same conversion in float64
per pixel, for pixel poses that vary down a column. The official code runs in float32 on world
coordinates, which at WOD's poses (~5e4 m from the world origin) rounds TOP points by ~1e-2 m;
the conformance tests hold ours to 1e-4 m against the official functions run in float64.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from conquer.wod.geometry import rotate_rpy
from conquer.wod.rays import Rays, column_azimuths, pixel_rays, sweep_transforms

#: Points of one frame: x, y, z, intensity, elongation.
POINT_FEATURES = 5

#: The version of ``_point_kernel.c`` this module calls; a build of another version (an edited
#: source not rebuilt) is not used.
KERNEL_VERSION = 9
try:
    import conquer.wod._point_kernel as _KERNEL
except ImportError:  # not built (no C compiler at install): the numpy path, same bits, ~1.5x slower
    _KERNEL = None
if getattr(_KERNEL, "VERSION", None) != KERNEL_VERSION:
    _KERNEL = None


def kernel_built() -> bool:
    """Whether the compiled range image kernel is built and of this version."""
    return _KERNEL is not None


@dataclass(frozen=True)
class LaserCalibration:
    """One lidar's calibration, as both WOD formats store it."""

    name: int  # LaserName code (TOP 1, FRONT 2, SIDE_LEFT 3, SIDE_RIGHT 4, REAR 5)
    extrinsic: np.ndarray  # [4, 4] float64, lidar -> vehicle
    beam_inclinations: np.ndarray | None  # [H] float64 ascending (TOP), None: uniform in [min, max]
    inclination_min: float
    inclination_max: float
    # Per image size, what the conversion derives from the calibration (read-only arrays). Not an
    # __init__ field: a replace() or copy with other values starts with an empty one.
    _memo: dict = dataclasses.field(default_factory=dict, init=False, compare=False, repr=False)

    def row_inclinations(self, height: int) -> np.ndarray:
        """Per-row inclination [H] (row 0 = highest beam), as the official code computes it."""
        incl = self._memo.get(height)
        if incl is None:
            incl = self._memo[height] = self._row_inclinations(height)
            incl.flags.writeable = False
        return incl

    def rays(self, height: int, width: int) -> Rays:
        """The lidar's pixel rays for a range image of this size (:func:`conquer.wod.rays.pixel_rays`)."""
        rays = self._memo.get((height, width))
        if rays is None:
            rays = self._memo[(height, width)] = pixel_rays(self.extrinsic, self.row_inclinations(height), width)
        return rays

    def _row_inclinations(self, height: int) -> np.ndarray:
        if self.beam_inclinations is not None and len(self.beam_inclinations):
            incl = np.asarray(self.beam_inclinations, dtype=np.float64)
            if incl.shape[0] != height:
                raise ValueError(f"{incl.shape[0]} beam inclinations for a range image of {height} rows")
        else:
            lo, hi = self.inclination_min, self.inclination_max
            incl = lo + (0.5 + np.arange(height, dtype=np.float64)) / height * (hi - lo)
        return incl[::-1]


def range_image_to_points(
    rng: np.ndarray,
    extrinsic: np.ndarray,
    inclination: np.ndarray,
    pixel_pose: np.ndarray | None = None,
    frame_pose: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points of the valid (range > 0) pixels of one range image.

    Args:
        rng: [H, W] ranges in metres.
        extrinsic: [4, 4] lidar -> vehicle.
        inclination: [H] per-row inclination (row 0 first).
        pixel_pose: optional [H, W, 6] roll, pitch, yaw, x, y, z of the vehicle in the
            world at each pixel's capture time (TOP lidar only).
        frame_pose: [4, 4] vehicle -> world at the frame timestamp; needed with pixel_pose.

    Returns:
        ``(xyz [N, 3] float64 in the vehicle frame, flat pixel indices [N])``.
    """
    height, width = rng.shape
    flat = np.flatnonzero(rng.reshape(-1) > 0)
    rows, cols = np.divmod(flat, width)
    r = rng.reshape(-1)[flat].astype(np.float64)
    # Trig once per column / row, then gather: 3 gathers instead of 4 trig calls per point.
    az = column_azimuths(extrinsic, width)
    cos_az, sin_az = np.cos(az)[cols], np.sin(az)[cols]
    r_cos_inc = r * np.cos(inclination)[rows]
    local = np.stack([cos_az * r_cos_inc, sin_az * r_cos_inc, np.sin(inclination)[rows] * r], axis=1)
    xyz = local @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    if pixel_pose is not None:
        if frame_pose is None:
            raise ValueError("frame_pose must be given with pixel_pose")
        pp = pixel_pose.reshape(-1, 6)[flat].astype(np.float64)
        world = rotate_rpy(xyz, pp[:, 0], pp[:, 1], pp[:, 2]) + pp[:, 3:6]
        xyz = (world - frame_pose[:3, 3]) @ frame_pose[:3, :3]  # inverse of a rigid transform
    return xyz, flat


@dataclass
class LaserImage:
    """One range image to convert: one lidar, one return."""

    image: np.ndarray  # [H, W, >=4] range, intensity, elongation, NLZ
    calib: LaserCalibration
    return_index: int
    pixel_pose: np.ndarray | None = None  # [H, W, 6] for TOP (return 1's pose serves both returns)

    def check(self) -> None:
        """ValueError for an image of the wrong shape, or inclinations / pixel pose that do not fit it."""
        if self.image.ndim != 3 or self.image.shape[2] < 4 or 0 in self.image.shape:
            raise ValueError(f"range image shape {self.image.shape}")
        if self.pixel_pose is not None and (self.pixel_pose.ndim != 3 or self.pixel_pose.shape[2] != 6
                                            or self.pixel_pose.shape[:2] != self.image.shape[:2]):
            raise ValueError(f"pixel pose shape {self.pixel_pose.shape} for a range image of shape {self.image.shape}")
        self.calib.row_inclinations(self.image.shape[0])


def point_cloud(images: Iterable[LaserImage], frame_pose: np.ndarray, kernel: bool | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points of a frame's range images, in the order given: ``(points [N, 5] float32 x, y, z,
    intensity, elongation; nlz [N] bool; lidar [N] uint8; return index [N] uint8)``.

    Points of the valid (range > 0) pixels, each ``origin + range * ray`` with the lidar's cached
    rays (:mod:`conquer.wod.rays`) in float32, the TOP sweep's motion applied per column; written
    straight into the output arrays (no per-lidar arrays to concatenate). ``images`` may be a
    generator that decodes each image as it is asked for: it is converted while it is still in the
    CPU's cache, and dropped before the next (measured: the kernel's pass 1.5x faster than over a
    frame's images decoded first). ``kernel``: convert with the compiled kernel (True), with numpy
    (False), or with the kernel where it is built (None); both give the same bits. Call
    :meth:`LaserImage.check` on each first.
    """
    if kernel and _KERNEL is None:
        raise RuntimeError("the compiled point kernel conquer.wod._point_kernel is not built")
    k = _KERNEL if kernel is None or kernel else None
    out = _Points()
    sweeps: dict[int, tuple] = {}  # one TOP pixel pose serves both returns: its transforms once
    for li in images:
        li = dataclasses.replace(li, image=np.ascontiguousarray(li.image, np.float32))
        h, w, channels = li.image.shape
        geometry, start = _geometry(li, frame_pose, sweeps, k), out.size
        if k is not None and geometry is not None:
            end, pixel = start, 0
            while pixel < h * w:  # the kernel stops when the arrays are full: grow them and go on
                if end == len(out.nlz):
                    out.reserve(end + 1, end)
                end, pixel = k.fill(li.image, h, w, channels, geometry.rays.directions, geometry.rotations_buffer(),
                                    geometry.offsets, out.points, out.nlz, end, pixel)
        else:  # the numpy path, or (None) a pixel pose that varies down a column: the exact float64 path
            flat = np.flatnonzero(li.image.reshape(-1, channels)[:, 0] > 0)
            end = start + len(flat)
            out.reserve(end, start)
            _fill_numpy(li, flat, geometry, frame_pose, out.points[start:end], out.nlz[start:end])
        out.add(end, li.calib.name, li.return_index)
    return out.arrays()


class _Points:
    """A frame's output arrays, grown as images come; sized by the frame before (a segment's frames
    hold about as many points), since allocating much more than is filled measured slower."""

    expected = 1 << 18  # the last frame's point count
    margin = 4096

    def __init__(self) -> None:
        n = int(_Points.expected * 1.1) + _Points.margin
        self.points = np.empty((n, POINT_FEATURES), np.float32)
        self.nlz = np.empty(n, bool)
        self.size = 0
        self.parts: list[tuple[int, int, int]] = []  # (count, lidar, return) per image

    def reserve(self, n: int, written: int) -> None:
        """Room for ``n`` points, the first ``written`` kept (not ndarray.resize: it zero-fills)."""
        if n > len(self.nlz):
            n = max(n, 2 * len(self.nlz))
            points, nlz = np.empty((n, POINT_FEATURES), np.float32), np.empty(n, bool)
            points[:written], nlz[:written] = self.points[:written], self.nlz[:written]
            self.points, self.nlz = points, nlz

    def add(self, end: int, lidar: int, ret: int) -> None:
        self.parts.append((end - self.size, lidar, ret))
        self.size = end

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        _Points.expected = self.size
        # Shrinks in place (realloc); these arrays own their data and no view of them is alive.
        self.points.resize((self.size, POINT_FEATURES), refcheck=False)
        self.nlz.resize(self.size, refcheck=False)
        counts, lidar, ret = (np.array(c, dtype=np.int64) for c in zip(*self.parts)) if self.parts else ([],) * 3
        return (self.points, self.nlz, np.repeat(np.asarray(lidar, np.uint8), counts),
                np.repeat(np.asarray(ret, np.uint8), counts))


@dataclass
class _Geometry:
    """A range image's float32 rays (:class:`conquer.wod.rays.Rays`) from one origin [3]; for the TOP
    sweep, turned by per-column ``rotations`` [W, 3, 3] and offset per column [W, 3], made from the
    column's pose (WOD fires a column at once: one pose per column)."""

    rays: Rays
    offsets: np.ndarray
    rotations: np.ndarray | None = None
    _turned: np.ndarray | None = None  # the numpy path's turned rays, once for both returns

    @property
    def sweep(self) -> bool:
        return self.rotations is not None

    def rotations_buffer(self) -> np.ndarray:
        return _EMPTY if self.rotations is None else self.rotations

    def turned(self, shape: tuple[int, int]) -> np.ndarray:
        """The sweep's rays [3, H * W], each column turned by its rotation, rounded as the kernel does:
        ``(R[c, 0] * d0 + R[c, 1] * d1) + R[c, 2] * d2`` in float32."""
        if self._turned is None:
            d, m = self.rays.directions.reshape(3, *shape), self.rotations
            self._turned = np.stack([(m[:, c, 0] * d[0] + m[:, c, 1] * d[1]) + m[:, c, 2] * d[2]
                                     for c in range(3)]).reshape(3, -1)
        return self._turned


_EMPTY = np.empty(0, np.float32)


def _geometry(li: LaserImage, frame_pose: np.ndarray, sweeps: dict[int, tuple], kernel) -> _Geometry | None:
    """The rays of ``li``, with the sweep's transforms for a TOP image with a pixel pose; None for a
    pixel pose that varies down a column (the exact per-pixel path)."""
    rays = li.calib.rays(*li.image.shape[:2])
    if li.pixel_pose is None:
        return _Geometry(rays, rays.origin.astype(np.float32))
    known = sweeps.get(id(li.pixel_pose))
    if known is None or known[0] is not li.pixel_pose:  # the pose is kept too: an id can be reused
        pose, geometry = np.ascontiguousarray(li.pixel_pose), None
        if _one_pose_per_column(pose, kernel):
            m, o = sweep_transforms(pose[0].astype(np.float64), frame_pose, rays.origin)
            geometry = _Geometry(rays, o, np.ascontiguousarray(m))
        known = sweeps[id(li.pixel_pose)] = (li.pixel_pose, geometry)
    return known[1]


def _one_pose_per_column(pose: np.ndarray, kernel) -> bool:
    """Whether every row of the C-contiguous pixel pose [H, W, 6] has the bytes of row 0."""
    if kernel is not None:
        return kernel.rows_equal(pose, pose.shape[0])
    rows = pose.reshape(pose.shape[0], -1).view(np.uint8)
    return bool((rows == rows[:1]).all())


def _fill_numpy(li: LaserImage, flat: np.ndarray, geometry: _Geometry | None, frame_pose: np.ndarray,
                points: np.ndarray, nlz: np.ndarray) -> None:
    """The numpy path: the points of the pixels ``flat`` written into ``points`` [N, 5] and ``nlz`` [N]."""
    feats = np.take(li.image.reshape(-1, li.image.shape[2]), flat, axis=0)  # take: 3x faster than [flat]
    rng, out = feats[:, 0], points[:, :3]
    h, w = li.image.shape[:2]
    if geometry is None:  # a pose that varies down a column: the exact per-pixel float64 path
        incl = li.calib.row_inclinations(h)
        out[:] = range_image_to_points(li.image[..., 0], li.calib.extrinsic, incl, li.pixel_pose, frame_pose)[0]
    elif not geometry.sweep:
        # Per coordinate on 1-D arrays: numpy's row-wise [N, 3] loops cost ~3x more.
        for k in range(3):
            np.multiply(np.take(geometry.rays.directions[k], flat), rng, out=out[:, k])
            out[:, k] += geometry.offsets[k]
    else:
        directions, col = geometry.turned((h, w)), flat % w
        for k in range(3):
            np.multiply(np.take(directions[k], flat), rng, out=out[:, k])
            out[:, k] += np.take(geometry.offsets[:, k], col)
    points[:, 3:5] = feats[:, 1:3]
    np.greater(feats[:, 3], 0, out=nlz)


def check_returns(returns) -> None:
    """Raise ValueError unless every return is 1 or 2."""
    for ret in returns:
        if ret not in (1, 2):
            raise ValueError(f"returns must be 1 and/or 2, got {ret}")
