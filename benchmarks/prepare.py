"""Prepare throughput, single core: our decode / full prepare vs the official WOD conversion.

Usage: .venv/bin/python benchmarks/prepare.py [--preset wod] [--frames 3] [--skip-official] [--format v2]

Generates a synthetic segment (by default the ``wod`` preset: real sensor resolution, a vehicle
~5e4 m from the world origin, tilted and irregular calibrations), times the decode floor
(protobuf parse + inflating the range images of the returns read and the TOP pixel pose, which
no converter can skip) and ``frame_points`` for first returns and for both, and the full
``prepare_segment`` (decode + voxelize + parquet + GT database, paper config) against
``tests/reference/official_convert.py`` (official ``frame_utils``, in ``.venv-wod``) on
the same frames, checks that both give the same points, and prints frames/s, ratios and
the prepare worker's peak RSS on a segment and on one twice as long (streaming check). The
floor and ``frame_points`` are timed in turns on each frame. It also prints the cache's bytes
per frame and the time of the reads its consumers make (points, voxels) against OpenPCDet's npy
per frame, and what the points would take stored as the source keeps them (range + pixel index).
With ``--format v2`` the same segments are also written as WOD v2 (parquet components, our
writer, one row group per frame; ``--v2-row-group-frames K`` regroups the lidar components K
frames per row group, 0 = one row group per file) and prepared from there: v2 vs v1 decode and
full-prepare frames/s on the same frames, and the v2 worker's peak RSS.

Over 400 lines because every comparison above runs on the same generated frames in one
process, so that its ratios are measured side by side.
"""

from __future__ import annotations

import os

# Before numpy is imported: BLAS/OpenMP pools would otherwise use every core.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "voxel_detr_wod.toml"
TARGET = 10.0
# One core for everything: the parent pins itself, children go through taskset.
CPU = min(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 0
TASKSET = ["taskset", "-c", str(CPU)] if shutil.which("taskset") else []


def prepare_worker(fmt: str, src: str, out: str) -> None:
    """Child process: one ``prepare_segment`` call; prints its wall time and manifest entry."""
    from conquer.config import load_config
    from conquer.data.prepare import prepare_segment
    from conquer.data.sources import Source

    cfg = load_config(CONFIG)
    source = Source("v1", Path(src), Path(src).name) if fmt == "v1" else Source("v2", Path(src).parents[1],
                                                                                  Path(src).stem)
    t0 = time.perf_counter()
    entry = prepare_segment(source, Path(out), cfg, "train", 1)  # train: GT database too
    seconds = time.perf_counter() - t0
    cache = sum(p.stat().st_size for p in Path(out).rglob("*.parquet")) / entry["frames"] / 2**20
    print(json.dumps({"seconds": seconds, "frames": entry["frames"], "rss": entry["peak_rss_mib"],
                      "cache_mib": cache}))


def run_prepare(src: Path, out: Path, fmt: str = "v1") -> dict:
    """``prepare_segment`` in a fresh pinned process, so its peak RSS is its own (v2: ``src`` is the
    segment's lidar component file)."""
    cmd = [*TASKSET, sys.executable, str(Path(__file__).resolve()), "--prepare-worker", fmt, str(src), str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"prepare worker failed (rc {res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def synth(workdir: Path, preset: str, frames: int, seed: int, fmt: str = "v1") -> tuple[Path, float]:
    """Write one segment; returns its path (v2: its lidar component file) and the generation seconds per frame."""
    from conquer.synth import get_preset, write_segment

    t0 = time.perf_counter()
    path, _ = write_segment(workdir / f"{preset}-{frames}f-{fmt}", get_preset(preset), frames, seed, fmt)
    return path, (time.perf_counter() - t0) / frames


def regroup(lidar_file: Path, frames_per_group: int) -> None:
    """Rewrite a v2 segment's lidar and lidar_pose files with ``frames_per_group`` frames per row group
    (0: one row group per file), as other writers may group them."""
    import pyarrow.parquet as pq

    for component, rows_per_frame in (("lidar", 5), ("lidar_pose", 1)):
        path = lidar_file.parents[1] / component / lidar_file.name
        table = pq.read_table(path)
        rows = len(table) if frames_per_group == 0 else frames_per_group * rows_per_frame
        pq.write_table(table, path, row_group_size=max(rows, 1))
        del table


def time_decode_v2(lidar_file: Path, passes: int = 3) -> float:
    """Median seconds per frame of the v2 reader over a segment (files in the page cache after pass 1)."""
    from conquer.wod.v2_reader import V2Segment, iter_frames

    seg = V2Segment(lidar_file.parents[1], lidar_file.stem)
    times = []
    for _ in range(passes):
        t0 = time.perf_counter()
        n = sum(1 for _ in iter_frames(seg, returns=(1, 2)))
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def time_decode(records: list[bytes], passes: int = 5, returns: tuple[int, ...] = (1, 2)
                ) -> tuple[float, float, list[np.ndarray]]:
    """Median seconds per frame of ``frame_points`` and of the decode floor on the same frames, timed in
    turns (frame by frame, each first in turn) so that the machine's load drifts alike for both; and the
    points of the first pass."""
    from conquer.wod.frame import frame_points

    frame_points(records[0])  # warm-up: first-call imports and allocator growth
    ours, floor, points = [], [], []
    for p in range(passes):
        for i, rec in enumerate(records):
            if (p + i) % 2:  # which goes first alternates: the second finds the record in the CPU's cache
                floor.append(floor_seconds(rec, returns))
            t0 = time.perf_counter()
            pts = frame_points(rec, returns=returns)
            ours.append(time.perf_counter() - t0)
            if not (p + i) % 2:
                floor.append(floor_seconds(rec, returns))
            if p == 0:
                points.append(pts)
    return statistics.median(ours), statistics.median(floor), points


def floor_seconds(record: bytes, returns: tuple[int, ...]) -> float:
    """Seconds of what any converter must do with one frame: parse the Frame and inflate the range images
    of ``returns`` and the TOP pixel pose, with the reader's inflate (isal, into buffers sized by the
    frame before)."""
    from conquer.wod import protos
    from conquer.wod.frame import inflate

    t0 = time.perf_counter()
    frame = protos.Frame.FromString(record)
    for laser in frame.lasers:
        for ret in returns:
            compressed = (laser.ri_return1 if ret == 1 else laser.ri_return2).range_image_compressed
            if compressed:  # read once: each read of a bytes field copies it
                inflate(compressed, ("floor", laser.name, ret))
        pose = laser.ri_return1.range_image_pose_compressed
        if pose:
            inflate(pose, ("floor", laser.name, 0))
    return time.perf_counter() - t0


def cache_against_npy(work: Path, cache: Path, records: list[bytes], passes: int = 3) -> list[tuple[str, str]]:
    """Bytes and read time per frame of our cache against OpenPCDet's npy per frame ([N, 6] float32: x, y, z,
    intensity, elongation, NLZ flag) for the same frames; both read from the page cache."""
    import pyarrow.parquet as pq

    from conquer.data.cache import POINT_COLUMNS, VOXEL_COLUMNS, _row_to_frame
    from conquer.wod.frame import decode_frame

    npy_dir = work / "npy"
    npy_dir.mkdir(exist_ok=True)
    paths = []
    for i, rec in enumerate(records):
        fd = decode_frame(rec)
        paths.append(npy_dir / f"{i:04d}.npy")
        np.save(paths[-1], np.concatenate([fd.points, fd.nlz[:, None].astype(np.float32)], axis=1))
    pf = pq.ParquetFile(next(cache.glob("*.parquet")))  # the shard, not the GT database beside it
    meta, n = pf.metadata, pf.metadata.num_row_groups
    points_bytes = sum(meta.row_group(g).column(c).total_compressed_size for g in range(n)
                       for c in range(meta.num_columns)
                       if meta.row_group(g).column(c).path_in_schema.split(".")[0] in ("points", "point_nlz"))
    # What each consumer reads: augmented training the points, inference the voxels (CacheSplit.read_frame).
    names = pf.schema_arrow.names
    reads = {"points": [c for c in names if c not in VOXEL_COLUMNS], "voxels": [c for c in names if c not in
                                                                              POINT_COLUMNS]}
    times: dict[str, list[float]] = {"points": [], "voxels": [], "npy": []}
    for _ in range(passes):
        for g in range(n):
            for what, columns in reads.items():
                t0 = time.perf_counter()
                _row_to_frame(pf.read_row_group(g, columns=columns))
                times[what].append(time.perf_counter() - t0)
        for path in paths:
            t0 = time.perf_counter()
            np.load(path)
            times["npy"].append(time.perf_counter() - t0)
    ms = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    npy = sum(p.stat().st_size for p in paths) / len(paths) / 2**20
    return [("npy per frame, OpenPCDet's points + NLZ (MiB)", f"{npy:.2f}"),
            ("cache points + NLZ columns per frame (MiB)", f"{points_bytes / n / 2**20:.2f}"),
            ("read a frame's points / voxels / npy (ms)", f"{ms['points']:.1f} / {ms['voxels']:.1f} / {ms['npy']:.1f}")]


def range_form_bytes(records: list[bytes]) -> float:
    """MiB per frame the points would take stored as the source keeps them (range, intensity, elongation,
    NLZ per valid pixel, with its lidar, return and pixel index) plus the TOP sweep's per-column
    transforms that rebuilding xyz would need: the cache layout that would match the source's size, not
    the one conquer keeps (xyz, as augmentation and users read it)."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from conquer.wod import protos
    from conquer.wod.frame import _laser_images
    from conquer.wod.rays import sweep_transforms

    total = 0
    for rec in records:
        frame = protos.Frame.FromString(rec)
        frame_pose = np.asarray(frame.pose.transform, dtype=np.float64).reshape(4, 4)
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("lidar", "ret", "pixel", "range", "intensity",
                                                              "elongation", "nlz")}
        sweep = None
        for li in _laser_images(frame, (1, 2)):
            flat = np.flatnonzero(li.image[..., 0].reshape(-1) > 0)
            feats = li.image.reshape(-1, li.image.shape[2])[flat]
            for key, values in (("lidar", np.full(len(flat), li.calib.name, np.uint8)),
                                ("ret", np.full(len(flat), li.return_index, np.uint8)),
                                ("pixel", flat.astype(np.int32)), ("range", feats[:, 0]),
                                ("intensity", feats[:, 1]), ("elongation", feats[:, 2]), ("nlz", feats[:, 3] > 0)):
                cols[key].append(values)
            if li.pixel_pose is not None and sweep is None:
                m, o = sweep_transforms(li.pixel_pose[0].astype(np.float64), frame_pose, li.calib.extrinsic[:3, 3])
                sweep = np.concatenate([m.reshape(-1, 9), o], axis=1)
        table = pa.table({k: [np.concatenate(v)] for k, v in cols.items()}
                         | {"sweep": [(sweep if sweep is not None else np.zeros((0, 12), np.float32)).reshape(-1)]})
        buf = io.BytesIO()
        floats = [f"{k}.list.element" for k in ("range", "intensity", "elongation", "sweep")]
        pq.write_table(table, buf, compression="zstd", use_dictionary=False, write_statistics=False,
                       use_byte_stream_split=floats, column_encoding={"pixel.list.element": "DELTA_BINARY_PACKED"})
        total += len(buf.getvalue())
    return total / len(records) / 2**20


def run_official(ref_python: Path, segment: Path, out: Path) -> np.lib.npyio.NpzFile:
    """The official conversion, pinned to one core with single-threaded TF pools."""
    # TF 2.12 honours these env vars (thread count matches the taskset one), so
    # official_convert.py needs no set_intra_op_parallelism_threads call.
    env = dict(os.environ, TF_NUM_INTRAOP_THREADS="1", TF_NUM_INTEROP_THREADS="1", OMP_NUM_THREADS="1")
    cmd = [*TASKSET, str(ref_python), str(ROOT / "tests/reference/official_convert.py"), str(segment), str(out)]
    res = subprocess.run(cmd + ["--returns", "1,2"], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        sys.exit(f"official conversion failed (rc {res.returncode}):\n{res.stderr[-3000:]}")
    return np.load(out)


def max_xyz_diff(ours: list[np.ndarray], official: np.lib.npyio.NpzFile) -> float:
    """Largest |ours - official| over x, y, z of all frames; inf if point counts differ."""
    worst = 0.0
    for i, pts in enumerate(ours):
        ref = official[f"points_{i}"]
        if ref.shape != pts.shape:
            print(f"frame {i}: {len(pts)} points ours vs {len(ref)} official")
            return float("inf")
        worst = max(worst, float(np.abs(pts[:, :3].astype(np.float64) - ref[:, :3]).max(initial=0.0)))
    return worst


def marginal(short: dict, long: dict) -> float:
    """Seconds per frame of a long segment: the segment of 2n frames minus the one of n, per frame (a
    segment's fixed costs, the process's first frame and the output checksum, drop out; WOD's hold ~200)."""
    return (long["seconds"] - short["seconds"]) / (long["frames"] - short["frames"])


def verdict(ratio: float) -> str:
    return "PASS" if ratio >= TARGET else "BELOW"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="wod")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", type=Path, default=None, help="kept if given; default a temp dir")
    ap.add_argument("--reference-python", type=Path, default=ROOT / ".venv-wod/bin/python")
    ap.add_argument("--skip-official", action="store_true")
    ap.add_argument("--format", choices=("v1", "v2"), default="v1", help="v2: also prepare the frames from WOD v2")
    ap.add_argument("--v2-row-group-frames", type=int, default=1)
    ap.add_argument("--prepare-worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.prepare_worker:
        prepare_worker(*args.prepare_worker)
        return 0
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {CPU})
    tmp = None if args.workdir else tempfile.TemporaryDirectory(prefix="conquer-bench-")
    work = args.workdir or Path(tmp.name)
    try:
        return bench(args, work)
    finally:
        if tmp is not None:
            tmp.cleanup()


def _official(args: argparse.Namespace, seg: Path, work: Path,
              ours: list[np.ndarray]) -> tuple[float | None, float | None, float]:
    """The official conversion on the same segment: (its median s/frame, the largest |xyz| difference
    from ours, the bound that difference is held to); Nones where it is skipped."""
    from conquer.synth import get_preset

    off_s = diff = None
    bound = 1e-3
    if args.skip_official:
        print("official: skipped (--skip-official)")
    elif not args.reference_python.exists():
        print(f"official: reference env not found at {args.reference_python}; official numbers skipped")
    else:
        official = run_official(args.reference_python, seg, work / "official.npz")
        # At WOD's poses the official float32 path is itself ~1e-2 m off (tests/reference hold ours to 1e-4 m
        # against it run in float64); near the origin it agrees to ~2e-5 m.
        far = float(np.abs(get_preset(args.preset).world_origin).max()) > 1e3
        bound, far_note = (3e-2, ", the official float32 error at ~5e4 m from the origin") if far else (1e-3, "")
        secs = official["seconds"]
        off_s = float(np.median(secs[1:] if len(secs) > 1 else secs))  # frame 0 pays TF warm-up
        diff = max_xyz_diff(ours, official)
        print(f"official: median {off_s * 1e3:.1f} ms/frame (frames: {', '.join(f'{s:.3f}' for s in secs)} s)")
        print(f"points ours vs official: max |xyz diff| {diff:.2e} m ({'OK' if diff < bound else 'MISMATCH'}: "
              f"below {bound:g} m{far_note})")
    return off_s, diff, bound


def bench(args: argparse.Namespace, work: Path) -> int:
    """The whole benchmark in ``work``; returns the exit status."""
    from conquer.wod.tfrecord import read_records

    n = args.frames
    print(f"preset {args.preset}, {n} frames, seed {args.seed}, cpu {CPU} ({'taskset' if TASKSET else 'no taskset'})")
    seg, synth_s = synth(work, args.preset, n, args.seed)
    seg2, _ = synth(work, args.preset, 2 * n, args.seed)
    print(f"synth: {synth_s:.2f} s/frame ({seg.stat().st_size / n / 2**20:.1f} MiB/frame)")

    records = [rec for _, rec in read_records(seg)]  # read first: file I/O is not timed
    from conquer.wod.range_image import kernel_built

    dec_s, floor2, ours = time_decode(records)
    dec1_s, floor1, _ = time_decode(records, returns=(1,))
    print(f"ours decode ({'compiled kernel' if kernel_built() else 'numpy path: the kernel is not built'}): median "
          f"{dec_s * 1e3:.1f} ms/frame, {np.mean([len(p) for p in ours]):.0f} points/frame; first returns "
          f"{dec1_s * 1e3:.1f} ms; floor {floor1 * 1e3:.1f} / {floor2 * 1e3:.1f} ms (first / both)")
    prep = run_prepare(seg, work / "cache1")
    prep2 = run_prepare(seg2, work / "cache2")
    prep_s = marginal(prep, prep2)
    print(f"ours prepare: {prep['seconds'] / n * 1e3:.1f} ms/frame ({n} frames), "
          f"{prep2['seconds'] / (2 * n) * 1e3:.1f} ms/frame ({2 * n} frames): {prep_s * 1e3:.1f} ms per further frame")

    off_s, diff, bound = _official(args, seg, work, ours)

    rows = [("ours frames/s (decode)", f"{1 / dec_s:.2f}"),
            ("ours frames/s (full prepare, per further frame)", f"{1 / prep_s:.2f}"),
            ("decode / floor, first returns (target <= 1.3x)", f"{dec1_s / floor1:.2f}x"),
            ("decode / floor, both returns (target <= 1.3x)", f"{dec_s / floor2:.2f}x"),
            ("cache bytes per frame (MiB)", f"{prep['cache_mib']:.2f}"),
            ("source tfrecord bytes per frame (MiB)", f"{seg.stat().st_size / n / 2**20:.2f}"),
            *cache_against_npy(work, work / "cache1", records),
            ("points stored as range + pixel index instead (MiB)", f"{range_form_bytes(records):.2f}")]
    if off_s is not None:
        rows += [
            ("official frames/s", f"{1 / off_s:.3f}"),
            (f"ratio decode / official (target >= {TARGET:g}x)", f"{off_s / dec_s:.2f}x {verdict(off_s / dec_s)}"),
            (f"ratio prepare / official (target >= {TARGET:g}x)", f"{off_s / prep_s:.2f}x {verdict(off_s / prep_s)}"),
            ("max |xyz diff| vs official (m)", f"{diff:.2e}"),
        ]
    rows += [(f"peak RSS prepare worker, {n} frames (MiB)", f"{prep['rss']:.0f}"),
             (f"peak RSS prepare worker, {2 * n} frames (MiB)", f"{prep2['rss']:.0f}")]
    if args.format == "v2":
        rows += bench_v2(args, work, dec_s, prep_s, ours)
    width = max(len(k) for k, _ in rows)
    print("\n" + "-" * (width + 16))
    for key, val in rows:
        print(f"{key:<{width}}  {val:>12}")
    print("-" * (width + 16))
    return 1 if diff is not None and not diff < bound else 0


def bench_v2(args: argparse.Namespace, work: Path, dec_s: float, prep_s: float, ours: list[np.ndarray]
             ) -> list[tuple[str, str]]:
    """The same frames from WOD v2: decode and full prepare against v1's, and the v2 worker's peak RSS."""
    from conquer.wod.v2_reader import V2Segment, iter_frames

    n, group = args.frames, args.v2_row_group_frames
    seg, _ = synth(work, args.preset, n, args.seed, "v2")
    seg2, _ = synth(work, args.preset, 2 * n, args.seed, "v2")
    if group != 1:
        regroup(seg, group)
        regroup(seg2, group)
    sizes = {c: (seg.parents[1] / c / seg.name).stat().st_size / n / 2**20 for c in ("lidar", "lidar_pose")}
    print(f"v2 files: lidar {sizes['lidar']:.1f} MiB/frame, lidar_pose {sizes['lidar_pose']:.1f} MiB/frame, "
          f"{'one row group per file' if group == 0 else f'{group} frame(s) per row group'}")
    first = next(iter_frames(V2Segment(seg.parents[1], seg.stem), returns=(1, 2)))[1].points
    same = first.shape == ours[0].shape and bool((first == ours[0]).all())
    v2_dec = time_decode_v2(seg)
    prep = run_prepare(seg, work / "cache_v2_1", "v2")
    prep2 = run_prepare(seg2, work / "cache_v2_2", "v2")
    v2_prep = marginal(prep, prep2)
    print(f"v2 decode: median {v2_dec * 1e3:.1f} ms/frame; prepare {prep['seconds'] / n * 1e3:.1f} ms/frame ({n} "
          f"frames), {prep2['seconds'] / (2 * n) * 1e3:.1f} ms/frame ({2 * n}): {v2_prep * 1e3:.1f} ms per further "
          "frame; "
          f"points of frame 0 {'equal' if same else 'DIFFER'} to v1's")
    return [("v2 frames/s (decode)", f"{1 / v2_dec:.2f}"),
            ("v2 frames/s (full prepare, per further frame)", f"{1 / v2_prep:.2f}"),
            ("ratio v2 / v1 frames/s (decode)", f"{dec_s / v2_dec:.2f}x"),
            ("ratio v2 / v1 frames/s (full prepare)", f"{prep_s / v2_prep:.2f}x"),
            (f"peak RSS v2 prepare worker, {n} frames (MiB)", f"{prep['rss']:.0f}"),
            (f"peak RSS v2 prepare worker, {2 * n} frames (MiB)", f"{prep2['rss']:.0f}")]


if __name__ == "__main__":
    sys.exit(main())
