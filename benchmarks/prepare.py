"""Prepare throughput, single core: our decode / full prepare vs the official WOD conversion.

Usage: .venv/bin/python benchmarks/prepare.py [--preset full] [--frames 3] [--skip-official]

Generates a synthetic segment, times ``frame_points`` (both returns) and the full
``prepare_segment`` (decode + voxelize + parquet + GT database, paper config) against
``tests/reference/official_convert.py`` (official ``frame_utils``, in ``.venv-wod``) on
the same frames, checks that both give the same points, and prints frames/s, ratios and
the prepare worker's peak RSS on a segment and on one twice as long (streaming check).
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


def prepare_worker(src: str, out: str) -> None:
    """Child process: one ``prepare_segment`` call; prints its wall time and manifest entry."""
    from conquer.config import load_config
    from conquer.data.prepare import prepare_segment

    cfg = load_config(CONFIG)
    t0 = time.perf_counter()
    entry = prepare_segment(Path(src), Path(out), cfg, "train", 1)  # train: GT database too
    print(json.dumps({"seconds": time.perf_counter() - t0, "frames": entry["frames"], "rss": entry["peak_rss_mib"]}))


def run_prepare(src: Path, out: Path) -> dict:
    """``prepare_segment`` in a fresh pinned process, so its peak RSS is its own."""
    cmd = [*TASKSET, sys.executable, str(Path(__file__).resolve()), "--prepare-worker", str(src), str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"prepare worker failed (rc {res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def synth(workdir: Path, preset: str, frames: int, seed: int) -> tuple[Path, float]:
    """Write one segment; returns its path and the generation seconds per frame."""
    from conquer.synth import get_preset, write_segment

    t0 = time.perf_counter()
    path, _ = write_segment(workdir / f"{preset}-{frames}f", get_preset(preset), frames, seed)
    return path, (time.perf_counter() - t0) / frames


def time_decode(records: list[bytes], passes: int = 3) -> tuple[float, list[np.ndarray]]:
    """Median seconds per ``frame_points`` call over ``passes`` passes (records in memory)."""
    from conquer.wod.frame import frame_points

    frame_points(records[0])  # warm-up: first-call imports and allocator growth
    times, points = [], []
    for p in range(passes):
        for rec in records:
            t0 = time.perf_counter()
            pts = frame_points(rec, returns=(1, 2))
            times.append(time.perf_counter() - t0)
            if p == 0:
                points.append(pts)
    return statistics.median(times), points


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


def verdict(ratio: float) -> str:
    return "PASS" if ratio >= TARGET else "BELOW"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="full")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", type=Path, default=None, help="kept if given; default a temp dir")
    ap.add_argument("--reference-python", type=Path, default=ROOT / ".venv-wod/bin/python")
    ap.add_argument("--skip-official", action="store_true")
    ap.add_argument("--prepare-worker", nargs=2, help=argparse.SUPPRESS)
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


def bench(args: argparse.Namespace, work: Path) -> int:
    """The whole benchmark in ``work``; returns the exit status."""
    from conquer.wod.tfrecord import read_records

    n = args.frames
    print(f"preset {args.preset}, {n} frames, seed {args.seed}, cpu {CPU} ({'taskset' if TASKSET else 'no taskset'})")
    seg, synth_s = synth(work, args.preset, n, args.seed)
    seg2, _ = synth(work, args.preset, 2 * n, args.seed)
    print(f"synth: {synth_s:.2f} s/frame ({seg.stat().st_size / n / 2**20:.1f} MiB/frame)")

    records = [rec for _, rec in read_records(seg)]  # read first: file I/O is not timed
    dec_s, ours = time_decode(records)
    print(f"ours decode: median {dec_s * 1e3:.1f} ms/frame, {np.mean([len(p) for p in ours]):.0f} points/frame")
    prep = run_prepare(seg, work / "cache1")
    prep2 = run_prepare(seg2, work / "cache2")
    prep_s = prep["seconds"] / prep["frames"]
    print(f"ours prepare: {prep_s * 1e3:.1f} ms/frame ({n} frames), "
          f"{prep2['seconds'] / prep2['frames'] * 1e3:.1f} ms/frame ({2 * n} frames)")

    off_s = diff = None
    if args.skip_official:
        print("official: skipped (--skip-official)")
    elif not args.reference_python.exists():
        print(f"official: reference env not found at {args.reference_python}; official numbers skipped")
    else:
        official = run_official(args.reference_python, seg, work / "official.npz")
        secs = official["seconds"]
        off_s = float(np.median(secs[1:] if len(secs) > 1 else secs))  # frame 0 pays TF warm-up
        diff = max_xyz_diff(ours, official)
        print(f"official: median {off_s * 1e3:.1f} ms/frame (frames: {', '.join(f'{s:.3f}' for s in secs)} s)")
        print(f"points ours vs official: max |xyz diff| {diff:.2e} m ({'OK' if diff < 1e-3 else 'MISMATCH'})")

    rows = [("ours frames/s (decode)", f"{1 / dec_s:.2f}"), ("ours frames/s (full prepare)", f"{1 / prep_s:.2f}")]
    if off_s is not None:
        rows += [
            ("official frames/s", f"{1 / off_s:.3f}"),
            (f"ratio decode / official (target >= {TARGET:g}x)", f"{off_s / dec_s:.2f}x {verdict(off_s / dec_s)}"),
            (f"ratio prepare / official (target >= {TARGET:g}x)", f"{off_s / prep_s:.2f}x {verdict(off_s / prep_s)}"),
            ("max |xyz diff| vs official (m)", f"{diff:.2e}"),
        ]
    rows += [(f"peak RSS prepare worker, {n} frames (MiB)", f"{prep['rss']:.0f}"),
             (f"peak RSS prepare worker, {2 * n} frames (MiB)", f"{prep2['rss']:.0f}")]
    width = max(len(k) for k, _ in rows)
    print("\n" + "-" * (width + 16))
    for key, val in rows:
        print(f"{key:<{width}}  {val:>12}")
    print("-" * (width + 16))
    return 1 if diff is not None and not diff < 1e-3 else 0


if __name__ == "__main__":
    sys.exit(main())
