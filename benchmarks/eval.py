"""Evaluation speed and memory: `conquer eval` (whole process) vs the official WOD metric op, same frames.

Usage: .venv/bin/python benchmarks/eval.py [--frames 10000] [--seed 0] [--repeat 3] [--skip-official]
       .venv/bin/python benchmarks/eval.py --frames 40000    # WOD-val scale (202 segments x ~200 frames)

Generates random frames with WOD-val-like density (~17 GT and ~30 predictions per frame: at
40,000 frames about 683k GT and 1.2M predictions), writes them as parquet box tables and as WOD
``Objects`` files (``.bin``, what every WOD detector exports and the official tools read), and times
``python -m conquer_cli eval`` end to end on each (process start, reading, validation, matching, AP,
range breakdown, sparsity, every output file) with no score threshold, against the official op
(op time only, measured inside the reference environment, its config with and without the range
breakdown) on the same boxes, all in turns (best of --repeat each: the machine's other load only
adds time, and in turns every one sees the same spells of it). Prints each time, the peak resident
memory of each `conquer eval` process, the ratios, the largest AP / APH difference, and the start-up
time of `conquer eval --help`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.box_table import BOX_COLUMNS, write_ground_truth  # noqa: E402
from conquer.eval.export import export_wod_bin  # noqa: E402
from conquer.eval.wod_metrics import effective_level  # noqa: E402
from tests.support.objects_files import write_objects  # noqa: E402
from tests.support.stress_frames import random_frames  # noqa: E402

WOD = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST"}


def _write_inputs(d: dict, fids: list[str], tmp: Path) -> None:
    """The frames' ground truth and predictions as eval's inputs: gt.parquet, pred.parquet, gt.bin, pred.bin."""
    gt = pa.table({"frame_id": [fids[i] for i in d["gt_frame"]],
                   **{c: d["gt_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                   "label": d["gt_type"], "num_points": d["gt_num_points"], "difficulty": d["gt_difficulty"]})
    write_ground_truth(gt, fids, tmp / "gt.parquet")
    pred = pa.table({"frame_id": [fids[i] for i in d["pd_frame"]],
                     **{c: d["pd_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                     "score": d["pd_score"], "label": d["pd_type"]})
    pq.write_table(pred, tmp / "pred.parquet")
    export_wod_bin(tmp / "pred.parquet", tmp / "pred.bin")
    write_objects(gt, tmp / "gt.bin", ground_truth=True)


# Runs a command and prints its peak RSS. A child's ru_maxrss starts from its parent's at fork (Linux
# keeps the high-water mark across exec), so the command is started from this small launcher, not
# from the benchmark, which holds the frames.
_LAUNCHER = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
             "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); sys.exit(r.returncode)")


def timed(cmd: list[str]) -> tuple[float, int]:
    """(wall seconds, peak resident KiB) of one process."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd[:5])} ... failed: {proc.stderr.strip()[-2000:]}")
    return seconds, int(proc.stderr.strip().splitlines()[-1])


def _ours(tmp: Path, kind: str) -> list[str]:
    return [sys.executable, "-m", "conquer_cli", "--quiet", "eval", "--predictions", str(tmp / f"pred.{kind}"),
            "--ground-truth", str(tmp / f"gt.{kind}"), "--score-threshold", "0", "--out", str(tmp / f"out_{kind}"),
            "--overwrite"]


def _official_arrays(d: dict) -> dict:
    keep = d["gt_num_points"] > 0
    return {"pd_box": d["pd_box"], "pd_type": d["pd_type"], "pd_score": d["pd_score"], "pd_frame": d["pd_frame"],
            "gt_box": d["gt_box"][keep], "gt_type": d["gt_type"][keep], "gt_frame": d["gt_frame"][keep],
            "gt_level": effective_level(d["gt_difficulty"], d["gt_num_points"])[keep]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-official", action="store_true")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs, for each, in turns")
    args = ap.parse_args()

    d = random_frames(args.frames, seed=args.seed)
    fids = [f"segment{i // 200:05d}/{1_550_000_000_000_000 + i * 100_000}" for i in range(args.frames)]
    print(f"{args.frames} frames, {len(d['gt_frame'])} GT, {len(d['pd_frame'])} predictions")
    help_s = min(timed([sys.executable, "-m", "conquer_cli", "eval", "--help"])[0] for _ in range(3))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _write_inputs(d, fids, tmp)
        arrays = _official_arrays(d)
        best = {k: (float("inf"), 0) for k in ("parquet", "bin")}
        off, off_range, official_error = None, None, None
        for _ in range(args.repeat):
            for kind in best:
                s, rss = timed(_ours(tmp, kind))
                best[kind] = (min(best[kind][0], s), max(best[kind][1], rss))
            if args.skip_official or official_error:
                continue
            try:
                from conquer.eval.official_backend import official_metrics

                off = _best(off, official_metrics(arrays, with_range=False, repeat=1))
                off_range = _best(off_range, official_metrics(arrays, with_range=True, repeat=1))
            except Exception as exc:  # noqa: BLE001 - report and keep our figures
                official_error = exc
        ours = json.loads((tmp / "out_bin" / "all" / "metrics.json").read_text())
        same = _same_numbers(tmp)
    print(f"`conquer eval --help` start-up (best of 3): {help_s:.2f} s")
    for kind, (s, rss) in best.items():
        print(f"ours, {kind:7s} inputs (whole process, best of {args.repeat}): {s:6.2f} s, "
              f"peak RSS {rss / 1024:6.0f} MiB")
    print(f"parquet and .bin inputs give the same metrics: {same}")
    if args.skip_official:
        return
    if official_error:
        print(f"official op unavailable: {official_error}")
        return
    diff = max(
        abs(ours[f"LEVEL_{L}"][n][m] - off[f"OBJECT_TYPE_TYPE_{WOD[n]}_LEVEL_{L}"][m])
        for L in (1, 2) for n in WOD for m in ("AP", "APH")
    )
    print(f"official op, OBJECT_TYPE + RANGE (best of {args.repeat}): {off_range['seconds']:.2f} s")
    print(f"official op, OBJECT_TYPE only:                {off['seconds']:.2f} s")
    print("-" * 64)
    for kind, (s, _) in best.items():
        print(f"ratio official (type + range) / ours, {kind:7s}  {off_range['seconds'] / s:6.2f}x  (ours' outputs)")
        print(f"ratio official (type only) / ours, {kind:7s}     {off['seconds'] / s:6.2f}x  (target >= 10x)")
    print(f"largest |AP/APH difference|                  {diff:.2e}")


def _same_numbers(tmp: Path) -> bool:
    """Whether the two evals' AP / APH blocks (per level and range) agree (the frame counts differ: an
    Objects file holds no frame without objects)."""
    a, b = (json.loads((tmp / f"out_{k}" / "all" / "metrics.json").read_text()) for k in ("parquet", "bin"))
    return all(a[k] == b[k] for k in ("LEVEL_1", "LEVEL_2", "range"))


def _best(a: dict | None, b: dict) -> dict:
    """The faster of two official results (same metrics, another time)."""
    return b if a is None or b["seconds"] < a["seconds"] else a


if __name__ == "__main__":
    main()
