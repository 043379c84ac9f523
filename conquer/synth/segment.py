"""Synthetic segments on disk: WOD file names, per-segment seeds, writing in parallel.

A segment is a TFRecord of ``Frame`` protos at 10 Hz, named as WOD names its files (WOD v1),
or the same Frames as WOD v2 component files (``<out>/<component>/<context name>.parquet``,
through :class:`conquer.wod.v2_writer.V2SegmentWriter`). Its seed alone fixes its content,
so a run gives the same files for any worker count and an interrupted run resumes by keeping
the segments already complete.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE
from conquer.errors import ConquerError
from conquer.synth.frame import render_frame
from conquer.synth.lidar import make_lidars
from conquer.synth.presets import SEGMENT_FORMATS, SynthPreset
from conquer.synth.scene import Scene, make_scene
from conquer.wod import protos
from conquer.wod.tfrecord import RecordWriter, count_records
from conquer.wod.v2_reader import V2Segment, count_frames
from conquer.wod.v2_writer import V2SegmentWriter

#: Segments start at a random time after this one (WOD-era timestamps, microseconds).
_START_MICROS = 1_550_000_000_000_000


def segment_name(rng: np.random.Generator) -> str:
    """A WOD-style context name: ``<20 digits>_<start>_000_<end>_000``."""
    digits = "".join(str(d) for d in rng.integers(0, 10, size=20))
    start = int(rng.integers(100, 9000))
    return f"{digits}_{start}_000_{start + 20}_000"


def segment_path(out_dir: str | Path, name: str) -> Path:
    """WOD's file naming: ``segment-<context name>_with_camera_labels.tfrecord``."""
    return Path(out_dir) / f"segment-{name}_with_camera_labels.tfrecord"


def segment_seed(seed: int, index: int) -> int:
    """Seed of segment ``index`` of a ``synth --seed seed`` run (independent of worker count)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _segment_stats(scene: Scene) -> protos.Context.Stats:
    """The context stats every frame of the segment carries (object counts per class)."""
    stats = protos.Context().stats
    stats.time_of_day, stats.location, stats.weather = "Day", "location_synthetic", "sunny"
    for code in (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_SIGN):
        oc = stats.laser_object_counts.add()
        oc.type, oc.count = code, int((scene.kind == code).sum())
    return stats


def _complete(out_dir: Path, name: str, frames: int, fmt: str) -> Path | None:
    """The segment's file (v2: its ``lidar`` component file) when a complete one of ``frames`` frames is there."""
    if fmt == "v1":
        path = segment_path(out_dir, name)
        return path if path.exists() and count_records(path) == frames else None
    seg = V2Segment(out_dir, name)
    if all(p.exists() for p in seg.files().values()) and count_frames(seg) == frames:
        return seg.file("lidar")
    return None


def write_segment(out_dir: str | Path, preset: SynthPreset, frames: int, seed: int, fmt: str = "v1"
                  ) -> tuple[Path, bool]:
    """Write one synthetic segment (``frames`` frames at 10 Hz) as WOD v1 or v2 (``fmt``).

    Returns ``(path, written)`` (v2: the path of its ``lidar`` component file); a complete
    segment already there (same seed, same frame count) is kept and ``written`` is False, so an
    interrupted ``synth`` resumes. Both formats hold the very same Frames.
    """
    if frames < 1:
        raise ValueError("frames must be >= 1")
    if fmt not in SEGMENT_FORMATS:
        raise ConquerError(f"segment format must be {' or '.join(SEGMENT_FORMATS)}, got {fmt!r}")
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    done = _complete(Path(out_dir), name, frames, fmt)
    if done is not None:
        return done, False
    scene = make_scene(preset, rng, name)
    lidars = make_lidars(preset)
    start_micros = _START_MICROS + int(rng.integers(0, 10**12))
    stats = _segment_stats(scene)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    writer = RecordWriter(segment_path(out_dir, name)) if fmt == "v1" else V2SegmentWriter(out_dir, name)
    with writer:
        for i in range(frames):
            record, _ = render_frame(scene, lidars, name, i, start_micros, preset, rng, stats)
            writer.write(record)
    return segment_path(out_dir, name) if fmt == "v1" else V2Segment(Path(out_dir), name).file("lidar"), True


def _write_one(args: tuple) -> tuple[str, bool]:
    """:func:`write_segment` on one job tuple (a picklable worker entry point)."""
    path, written = write_segment(*args)
    return str(path), written


def synthesize(
    out_dir: str | Path,
    segments: int,
    frames: int,
    preset: SynthPreset,
    seed: int = 0,
    workers: int = 1,
    on_segment: Callable[[str, bool], None] | None = None,
    fmt: str = "v1",
) -> list[Path]:
    """Write ``segments`` segments of ``frames`` frames each into ``out_dir``, in parallel, as
    WOD v1 ``.tfrecord`` files or (``fmt="v2"``) a WOD v2 root.

    ``on_segment(path, written)`` is called as each segment is done, in segment order.
    """
    if segments < 1 or frames < 1:
        raise ValueError("segments and frames must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(out, preset, frames, segment_seed(seed, i), fmt) for i in range(segments)]
    paths: list[Path] = []
    parallel = workers > 1 and segments > 1
    if parallel:
        pool = ProcessPoolExecutor(max_workers=min(workers, segments), mp_context=mp.get_context("spawn"))
        results = pool.map(_write_one, jobs)
    else:
        results = map(_write_one, jobs)
    try:
        for path, written in results:
            paths.append(Path(path))
            if on_segment:
                on_segment(path, written)
    finally:
        if parallel:
            pool.shutdown(wait=True, cancel_futures=True)
    return paths
