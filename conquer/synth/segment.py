"""Synthetic segments on disk: WOD file names, per-segment seeds, writing in parallel.

A segment is a TFRecord of ``Frame`` protos at 10 Hz, named as WOD names its files. Its
seed alone fixes its content, so a run gives the same files for any worker count and an
interrupted run resumes by keeping the segments already complete.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE
from conquer.synth.frame import render_frame
from conquer.synth.lidar import make_lidars
from conquer.synth.presets import SynthPreset
from conquer.synth.scene import Scene, make_scene
from conquer.wod import protos
from conquer.wod.tfrecord import RecordWriter, count_records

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


def write_segment(out_dir: str | Path, preset: SynthPreset, frames: int, seed: int) -> tuple[Path, bool]:
    """Write one synthetic segment (``frames`` frames at 10 Hz).

    Returns ``(path, written)``; a complete segment already at ``path`` (same seed, same
    frame count) is kept and ``written`` is False, so an interrupted ``synth`` resumes.
    """
    if frames < 1:
        raise ValueError("frames must be >= 1")
    rng = np.random.default_rng(seed)
    name = segment_name(rng)
    path = segment_path(out_dir, name)
    if path.exists() and count_records(path) == frames:
        return path, False
    scene = make_scene(preset, rng, name)
    lidars = make_lidars(preset)
    start_micros = _START_MICROS + int(rng.integers(0, 10**12))
    stats = _segment_stats(scene)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    with RecordWriter(path) as writer:
        for i in range(frames):
            record, _ = render_frame(scene, lidars, name, i, start_micros, preset, rng, stats)
            writer.write(record)
    return path, True


def _write_one(args: tuple) -> tuple[str, bool]:
    """:func:`write_segment` on one job tuple (a picklable worker entry point)."""
    out_dir, preset, frames, seed = args
    path, written = write_segment(out_dir, preset, frames, seed)
    return str(path), written


def synthesize(
    out_dir: str | Path,
    segments: int,
    frames: int,
    preset: SynthPreset,
    seed: int = 0,
    workers: int = 1,
    on_segment: Callable[[str, bool], None] | None = None,
) -> list[Path]:
    """Write ``segments`` segments of ``frames`` frames each into ``out_dir``, in parallel.

    ``on_segment(path, written)`` is called as each segment is done, in segment order.
    """
    if segments < 1 or frames < 1:
        raise ValueError("segments and frames must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(out, preset, frames, segment_seed(seed, i)) for i in range(segments)]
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
