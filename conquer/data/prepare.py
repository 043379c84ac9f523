"""``conquer prepare``: WOD segments -> parquet voxel caches (+ GT database), parallel and resumable.

Each segment is read as a stream of frames (one decoded frame in memory at a time) and
written as row groups into a temporary parquet file that is renamed when the segment
is complete, so a killed run never leaves a partial shard. The split's manifest is
rewritten (atomically) after every finished segment; a second run skips every segment
whose shard is in the manifest with a matching checksum and source size.

Over 400 lines because a run's steps (arguments, manifest, the serial and the pooled loop)
share one book of what is done (:class:`_Book`); the frame conversion, the cache format, the
GT database and the shard plan are their own modules.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue as queue_mod
import resource
import shutil
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from conquer.config import Config
from conquer.data.cache import (
    SCHEMA_VERSION,
    file_metadata,
    frame_schema,
    frame_table,
    read_manifests,
)
from conquer.data.gt_database import gt_schema, object_rows
from conquer.data.integrity import entry_files
from conquer.data.layout import (
    GT_DATABASE_DIR,
    LEGACY_GT_DATABASE_DIR,
    LEGACY_MANIFEST_GLOB,
    MANIFEST_GLOB,
    gt_database_file,
    is_legacy_split_dir,
    manifest_name,
    split_name,
)
from conquer.data.shard_writer import AtomicParquetWriter
from conquer.data.sources import Source, find_sources
from conquer.data.voxelize import voxelize
from conquer.errors import CacheMismatchError, ConquerError, DataError
from conquer.files import TEMP_GLOB, sha256_file, stale_temp, write_json_atomic
from conquer.frame_id import frame_rng
from conquer.wod.frame import FrameData


@dataclass
class PrepareSummary:
    """What a prepare run did."""

    split: str
    out_dir: Path
    prepared: list[str] = field(default_factory=list)  # segments written by this run
    resumed: list[str] = field(default_factory=list)  # segments already done, skipped
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason) of corrupt inputs
    #: Per skipped file, its intact frames (framed records; none of them is in the cache).
    skipped_frames: dict[str, int] = field(default_factory=dict)
    frames: int = 0  # frames written by this run
    gt_objects: int = 0
    seconds: float = 0.0
    peak_rss_mib: float = 0.0  # largest peak RSS of one worker process


def select_shard(files: list[Source], shard: tuple[int, int] | None) -> list[Source]:
    """Segments of shard ``i`` of ``n`` (round robin over the sorted list)."""
    if shard is None:
        return files
    i, n = shard
    return files[i::n]


def build_frame(fd: FrameData, cfg: Config, with_labels: bool) -> dict:
    """A decoded frame -> the dict of arrays one cache row is made of."""
    vox = voxelize(fd.points, cfg.voxel, frame_rng(fd.frame_id))
    frame = {
        "frame_id": fd.frame_id,
        "segment": fd.segment,
        "timestamp_micros": fd.timestamp_micros,
        "pose": fd.pose,
        "points": fd.points,
        "point_nlz": fd.nlz,
        "voxel_coords": vox.coords,
        "voxel_features": vox.features,
        "voxel_num_points": vox.num_points,
    }
    if with_labels:
        lab = fd.labels
        frame.update(
            gt_boxes=lab["boxes"],
            gt_label=lab["label"],
            gt_num_points=lab["num_points"],
            gt_difficulty=lab["difficulty"],
            gt_id=lab["id"],
            gt_speed=lab["speed"],
        )
    return frame


_progress_queue = None


def _init_worker(q) -> None:
    global _progress_queue
    _progress_queue = q


def _report(n: int) -> None:
    if _progress_queue is not None:
        _progress_queue.put(n)


def prepare_segment(src: Source | Path, split_dir: Path, cfg: Config, split: str, frame_stride: int) -> dict:
    """Convert one segment; returns its manifest entry. Raises DataError for a damaged input."""
    src = src if isinstance(src, Source) else Source("v1", Path(src), Path(src).name)
    with_labels = split != "test"
    meta = file_metadata(cfg.voxel, split, frame_stride, src.name)
    writer = gt_writer = None
    segment = None
    frame_ids: list[str] = []
    gt_objects = 0
    try:
        for index, fd in src.frames(cfg.voxel.returns, with_labels, frame_stride):
            if segment is None:
                segment = fd.segment or Path(src.name).stem
                writer = AtomicParquetWriter(
                    split_dir / f"{segment}.parquet", frame_schema(with_labels), meta, cfg.prepare.compression_level
                )
                if split == "train":
                    gt_writer = AtomicParquetWriter(
                        gt_database_file(split_dir, segment), gt_schema(), meta
                    )
            elif fd.segment and fd.segment != segment:
                raise DataError(f"frame {index} belongs to segment {fd.segment!r}, not {segment!r}", src.path)
            frame = build_frame(fd, cfg, with_labels)
            writer.write(frame_table(frame, with_labels))
            if gt_writer is not None:
                rows = object_rows(frame, cfg.prepare, index)
                if len(rows):
                    gt_writer.write(rows)
                gt_objects += len(rows)
            frame_ids.append(fd.frame_id)
            _report(1)
        if writer is None:
            raise DataError("no frames (empty file)", src.path)
        # The v2 record checksums every component file: the resume keys on them.
        source = src.record(with_labels, checksums=src.format == "v2")
        writer.close()
        if gt_writer is not None:
            gt_writer.close()
    except BaseException:
        for w in (writer, gt_writer):
            if w is not None and w.tmp.exists():
                w.abort()
        raise
    out = writer.path
    return {
        "segment": segment,
        "file": out.name,
        "frames": len(frame_ids),
        "frame_ids": frame_ids,
        "sha256": sha256_file(out),
        # The segment's GT-database file (train splits), checked on resume and by `conquer info --verify`.
        "gt_sha256": sha256_file(gt_writer.path) if gt_writer is not None else None,
        "source": src.name,
        **source,
        "gt_objects": gt_objects,
        "peak_rss_mib": peak_rss_mib(),
    }


def peak_rss_mib() -> float:
    """This process's peak resident memory (MiB). Linux's ``VmHWM`` where there is one: ``ru_maxrss``
    survives ``exec``, so a worker started by a big parent would report the parent's peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _check_writable(split_dir: Path) -> None:
    try:
        split_dir.mkdir(parents=True, exist_ok=True)
        probe = split_dir / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConquerError(f"cannot write to output folder {split_dir}: {exc.strerror or exc}") from None


def _clear_split(split_dir: Path) -> None:
    for p in split_dir.glob("*.parquet"):
        p.unlink()
    for pattern in (MANIFEST_GLOB, LEGACY_MANIFEST_GLOB):
        for p in split_dir.glob(pattern):
            p.unlink()
    for folder in (GT_DATABASE_DIR, LEGACY_GT_DATABASE_DIR):
        shutil.rmtree(split_dir / folder, ignore_errors=True)


def _remove_stale_temps(split_dir: Path) -> None:
    """Temp files of killed runs; never those of a prepare still writing (another shard)."""
    for folder in (split_dir, split_dir / GT_DATABASE_DIR):
        for p in folder.glob(TEMP_GLOB):
            if stale_temp(p):
                p.unlink(missing_ok=True)


def prepare(
    src: str | Path,
    out: str | Path,
    split: str,
    cfg: Config,
    workers: int = 1,
    frame_stride: int = 1,
    shard: tuple[int, int] | None = None,
    skip_corrupt: bool = False,
    overwrite: bool = False,
    source_format: str = "auto",
    on_progress: Callable[[int, int], None] | None = None,
    on_segment: Callable[[str, str], None] | None = None,
) -> PrepareSummary:
    """Prepare the segments of ``src`` into ``out/<split>/``.

    ``on_progress(frames_done, frames_total)`` is called as frames complete;
    ``on_segment(file, status)`` once per segment ("done", "resumed", "skipped: ...").
    """
    t0 = time.perf_counter()
    split = split_name(split)
    _check_arguments(frame_stride, shard)
    files = select_shard(find_sources(src, source_format, with_labels=split != "test"), shard)
    split_dir = Path(out) / split
    _check_writable(split_dir)
    _remove_stale_temps(split_dir)
    manifest_path = split_dir / manifest_name(shard)
    manifest, done = _open_manifest(split_dir, manifest_path, cfg, split, frame_stride, overwrite)
    book = _Book(manifest, manifest_path, PrepareSummary(split=split, out_dir=split_dir), skip_corrupt, on_segment)
    todo = _still_to_do(files, done, split_dir, book, with_labels=split != "test")
    todo, total = _count_frames(todo, frame_stride, book)

    def progress(frames_done: int) -> None:
        if on_progress:
            on_progress(frames_done, total)

    progress(0)
    # Until this run has been through every segment of its shard, the split is not whole.
    manifest.update(shard_plan=list(shard) if shard else None, complete=False)
    if not manifest["shards"] and not todo:
        write_json_atomic(manifest_path, manifest)
    job = (split_dir, cfg, split, frame_stride)
    if workers <= 1 or len(todo) <= 1:
        _prepare_serially(todo, job, book, progress)
    else:
        _prepare_in_pool(todo, job, book, workers, progress)
    if not manifest["shards"] and not book.summary.resumed:
        raise ConquerError(f"no segment of {src} could be prepared "
                           f"(all {len(book.summary.skipped)} skipped as corrupt)")
    manifest.update(complete=True, skipped=[[where, why, book.summary.skipped_frames[where]]
                                            for where, why in book.summary.skipped])
    write_json_atomic(manifest_path, manifest)
    book.summary.seconds = time.perf_counter() - t0
    return book.summary


def _check_arguments(frame_stride: int, shard: tuple[int, int] | None) -> None:
    if frame_stride < 1:
        raise ConquerError("--frame-stride must be >= 1")
    if shard is not None and not (0 <= shard[0] < shard[1]):
        raise ConquerError(f"--shard i/n needs 0 <= i < n, got {shard[0]}/{shard[1]}")


def _open_manifest(split_dir: Path, manifest_path: Path, cfg: Config, split: str, frame_stride: int,
                   overwrite: bool) -> tuple[dict, dict]:
    """This shard's manifest (read, or new) and every segment entry the split's manifests hold.
    A split prepared with another voxel config, stride or schema is refused (or cleared with ``overwrite``)."""
    fingerprint = cfg.voxel.fingerprint()
    if is_legacy_split_dir(split_dir) and not overwrite:
        raise CacheMismatchError(f"{split_dir} was prepared by an older conquer (cache schema 1: manifest.json "
                                 "beside the shards); add --overwrite to rebuild it, or use another output folder")
    existing = read_manifests(split_dir)
    if overwrite and (existing or is_legacy_split_dir(split_dir)):
        _clear_split(split_dir)
        existing = []
    for m in existing:
        if m.get("voxel_fingerprint") != fingerprint or m.get("frame_stride") != frame_stride or (
            m.get("schema_version") != SCHEMA_VERSION
        ):
            raise CacheMismatchError(
                f"{split_dir} was prepared with another voxel config, frame stride or schema "
                f"(voxel {m.get('voxel_fingerprint')}, stride {m.get('frame_stride')}, schema "
                f"{m.get('schema_version')}; this run: voxel {fingerprint}, stride {frame_stride}, schema "
                f"{SCHEMA_VERSION}); use another output folder or add --overwrite to rebuild it"
            )
    manifest = json.loads(manifest_path.read_text()) if existing and manifest_path.exists() else None
    if manifest is None:
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "split": split,
            "voxel_fingerprint": fingerprint,
            "voxel_config": cfg.to_dict()["voxel"],
            "frame_stride": frame_stride,
            "shards": {},
        }
    done: dict = {}
    for m in existing:
        done.update(m.get("shards", {}))
    return manifest, done


@dataclass
class _Book:
    """The manifest and summary of a prepare run, written as each segment finishes."""

    manifest: dict
    path: Path
    summary: PrepareSummary
    skip_corrupt: bool
    on_segment: Callable[[str, str], None] | None

    def record(self, f: Source, entry: dict) -> None:
        self.manifest["shards"][entry["segment"]] = {k: v for k, v in entry.items() if k != "peak_rss_mib"}
        write_json_atomic(self.path, self.manifest)
        s = self.summary
        s.prepared.append(entry["segment"])
        s.frames += entry["frames"]
        s.gt_objects += entry["gt_objects"]
        s.peak_rss_mib = max(s.peak_rss_mib, entry["peak_rss_mib"])
        self.tell(f, "done")

    def failed(self, f: Source, exc: DataError) -> None:
        if not self.skip_corrupt:
            raise exc
        self.summary.skipped.append((f.where, str(exc)))
        self.summary.skipped_frames[f.where] = f.intact_frames()
        self.tell(f, f"skipped: {exc}")

    def tell(self, f: Source, status: str) -> None:
        if self.on_segment:
            self.on_segment(f.where, status)


def _still_to_do(files: list[Source], done: dict, split_dir: Path, book: _Book, with_labels: bool) -> list[Source]:
    """The segments without a finished, intact shard made from the same input files."""
    todo: list[Source] = []
    for f in files:
        entry = next((e for e in done.values() if e.get("source") == f.name), None)
        if (
            entry is not None
            and f.unchanged(entry, with_labels)
            and all(p.exists() and sha256_file(p) == want for p, want in entry_files(split_dir, entry))
        ):
            book.summary.resumed.append(entry["segment"])
            book.tell(f, "resumed")
            continue
        todo.append(f)
    return todo


def _count_frames(todo: list[Source], frame_stride: int, book: _Book) -> tuple[list[Source], int]:
    """(the segments whose frames could be counted, how many frames they will write); a segment that
    cannot be read is skipped (``--skip-corrupt``) or stops the run."""
    kept, total = [], 0
    for f in todo:
        try:
            total += -(-f.count_frames() // frame_stride)
        except DataError as exc:
            book.failed(f, exc)
            continue
        kept.append(f)
    return kept, total


def _prepare_serially(todo: list[Source], job: tuple, book: _Book, progress: Callable[[int], None]) -> None:
    done_frames = 0
    for f in todo:
        try:
            entry = prepare_segment(f, *job)
        except DataError as exc:
            book.failed(f, exc)
            continue
        done_frames += entry["frames"]
        progress(done_frames)
        book.record(f, entry)


def _prepare_in_pool(todo: list[Source], job: tuple, book: _Book, workers: int,
                     progress: Callable[[int], None]) -> None:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                               initargs=(q,))
    futures: dict[Future, Source] = {pool.submit(prepare_segment, f, *job): f for f in todo}
    done_frames = 0
    try:
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            while True:
                try:
                    done_frames += q.get_nowait()
                except queue_mod.Empty:
                    break
            progress(done_frames)
            for fut in finished:
                exc = fut.exception()
                if exc is None:
                    book.record(futures[fut], fut.result())
                elif isinstance(exc, DataError):
                    book.failed(futures[fut], exc)
                else:
                    raise exc
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        # Segments that finished while we were stopping are kept, not lost.
        for fut, f in futures.items():
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                entry = fut.result()
                if entry["segment"] not in book.manifest["shards"]:
                    book.record(f, entry)
        raise
    pool.shutdown(wait=True)
