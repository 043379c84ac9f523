"""Evaluation speed: `conquer eval` (whole process) vs the official WOD metric op, same frames.

Usage: .venv/bin/python benchmarks/eval.py [--frames 10000] [--seed 0] [--skip-official]

Generates random frames with WOD-val-like density (~18 GT and ~34 predictions per frame:
at 10,000 frames about 180k GT and 340k predictions), writes them as parquet, and times
``python -m conquer_cli eval`` end to end (process start, parquet reading, validation,
matching, AP, range breakdown, sparsity, all output files) with no score threshold,
against the official op (op time only, measured inside the reference environment) on
the same boxes. Prints both times, the ratio and the largest AP / APH difference.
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
from conquer.eval.wod_metrics import effective_level  # noqa: E402
from tests.support.stress_frames import random_frames  # noqa: E402

WOD = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST"}


def _write_inputs(d: dict, fids: list[str], tmp: Path) -> None:
    """The frames' ground truth and predictions as eval's parquet inputs (gt.parquet, pred.parquet)."""
    gt = pa.table({"frame_id": [fids[i] for i in d["gt_frame"]],
                   **{c: d["gt_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                   "label": d["gt_type"], "num_points": d["gt_num_points"], "difficulty": d["gt_difficulty"]})
    write_ground_truth(gt, fids, tmp / "gt.parquet")
    pred = pa.table({"frame_id": [fids[i] for i in d["pd_frame"]],
                     **{c: d["pd_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                     "score": d["pd_score"], "label": d["pd_type"]})
    pq.write_table(pred, tmp / "pred.parquet")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-official", action="store_true")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs, for both, in turns")
    args = ap.parse_args()

    d = random_frames(args.frames, seed=args.seed)
    fids = [f"segment{i // 200:05d}/{1_550_000_000_000_000 + i * 100_000}" for i in range(args.frames)]
    print(f"{args.frames} frames, {len(d['gt_frame'])} GT, {len(d['pd_frame'])} predictions")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _write_inputs(d, fids, tmp)

        cmd = [sys.executable, "-m", "conquer_cli", "--quiet", "eval", "--predictions", str(tmp / "pred.parquet"),
               "--ground-truth", str(tmp / "gt.parquet"), "--score-threshold", "0", "--out", str(tmp / "out")]
        keep = d["gt_num_points"] > 0
        arrays = {"pd_box": d["pd_box"], "pd_type": d["pd_type"], "pd_score": d["pd_score"],
                  "pd_frame": d["pd_frame"], "gt_box": d["gt_box"][keep], "gt_type": d["gt_type"][keep],
                  "gt_frame": d["gt_frame"][keep],
                  "gt_level": effective_level(d["gt_difficulty"], d["gt_num_points"])[keep]}
        # Ours and the official op in turns, best of N each: the machine's other load only
        # adds time, and in turns both see the same spells of it.
        ours_s, off, off_range, official_error = float("inf"), None, None, None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            ours_s = min(ours_s, time.perf_counter() - t0)
            if proc.returncode != 0:
                sys.exit(f"conquer eval failed: {proc.stderr.strip()}")
            if args.skip_official or official_error:
                continue
            try:
                from conquer.eval.official_backend import official_metrics

                off = _best(off, official_metrics(arrays, with_range=False, repeat=1))
                off_range = _best(off_range, official_metrics(arrays, with_range=True, repeat=1))
            except Exception as exc:  # noqa: BLE001 - report and keep our figure
                official_error = exc
        ours = json.loads((tmp / "out" / "all" / "metrics.json").read_text())
        print(f"ours (whole process, incl. range breakdown and outputs, best of {args.repeat}): {ours_s:.2f} s")
        if args.skip_official:
            return
        if official_error:
            print(f"official op unavailable: {official_error}")
            return
    diff = max(
        abs(ours[f"LEVEL_{L}"][n][m] - off[f"OBJECT_TYPE_TYPE_{WOD[n]}_LEVEL_{L}"][m])
        for L in (1, 2) for n in WOD for m in ("AP", "APH")
    )
    print(f"official op, OBJECT_TYPE only (best of {args.repeat}): {off['seconds']:.2f} s")
    print(f"official op, OBJECT_TYPE + RANGE:      {off_range['seconds']:.2f} s")
    print("-" * 56)
    print(f"ratio official (type only) / ours      {off['seconds'] / ours_s:.2f}x  (target >= 2x)")
    print(f"ratio official (type + range) / ours   {off_range['seconds'] / ours_s:.2f}x")
    print(f"largest |AP/APH difference|            {diff:.2e}")


def _best(a: dict | None, b: dict) -> dict:
    """The faster of two official results (same metrics, another time)."""
    return b if a is None or b["seconds"] < a["seconds"] else a


if __name__ == "__main__":
    main()
