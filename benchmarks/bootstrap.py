"""The paired segment bootstrap: summing per-segment counts vs re-evaluating each resample.

Usage: .venv/bin/python benchmarks/bootstrap.py [--segments 12] [--frames-per-segment 5] [--seeds 3]
       [--resamples 1000]

Builds two "models" (random stress frames, see tests/support/stress_frames.py) x ``--seeds``
runs on the same segments, evaluates each once (writing segment_counts.parquet), then
times in the same run:
  bootstrap   paired_bootstrap over all runs (mAPH/L2, duplicate FP/scene, preds/scene)
  re-match    one direct evaluation of one resample (select + match + AP, as `conquer eval`),
              times resamples x runs: what a bootstrap without per-segment counts would cost
and prints the ratio re-match / bootstrap.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.eval.bootstrap import paired_bootstrap, resample_weights  # noqa: E402
from conquer.eval.evaluate import evaluate_variant  # noqa: E402
from conquer.eval.loading import Boxes  # noqa: E402
from conquer.eval.segment_counts import SegmentCounts  # noqa: E402
from conquer.eval.selection import EvalConfig, Selection  # noqa: E402
from tests.support.stress_frames import random_frames  # noqa: E402


def _model(n_frames: int, seed: int) -> tuple[Boxes, Boxes]:
    d = random_frames(n_frames, seed=seed)
    gt = Boxes(frame=d["gt_frame"], box=d["gt_box"], label=d["gt_type"].astype(np.int64),
               num_points=d["gt_num_points"], difficulty=d["gt_difficulty"],
               ids=pa.array([f"g{i}" for i in range(len(d["gt_frame"]))], pa.string()))
    pred = Boxes(frame=d["pd_frame"], box=d["pd_box"], label=d["pd_type"].astype(np.int64), score=d["pd_score"])
    return gt, pred


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=12)
    ap.add_argument("--frames-per-segment", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--resamples", type=int, default=1000)
    args = ap.parse_args()
    n = args.segments * args.frames_per_segment
    fids = [f"seg{i // args.frames_per_segment:04d}/{i}" for i in range(n)]
    cfg = EvalConfig(Selection(score_threshold=0.0, top_n=300))
    gt, _ = _model(n, seed=0)  # one ground truth; the models' predictions differ by seed
    runs: dict[str, list[SegmentCounts]] = {"A": [], "B": []}
    t0 = time.perf_counter()
    for side, base in (("A", 100), ("B", 200)):
        for s in range(args.seeds):
            _, pred = _model(n, seed=0)
            rng = np.random.default_rng(base + s)
            pred.score = np.clip(pred.score + rng.normal(0, 0.1, len(pred.score)), 0, 1).astype(np.float32)
            runs[side].append(evaluate_variant(pred, gt, fids, cfg, {}).segment_counts)
    t_eval = (time.perf_counter() - t0) / (2 * args.seeds)
    t0 = time.perf_counter()
    res = paired_bootstrap(runs["A"], runs["B"], resamples=args.resamples, seed=0)
    t_boot = time.perf_counter() - t0
    # One direct evaluation of one resample: its frames duplicated as the weights say.
    w = resample_weights(args.segments, 1, seed=1)[0]
    seg_of_frame = np.arange(n) // args.frames_per_segment
    frames = np.concatenate([np.flatnonzero(seg_of_frame == s) for s in range(args.segments) for _ in range(w[s])])
    new_index = {f: [] for f in range(n)}
    for j, f in enumerate(frames):
        new_index[f].append(j)

    def remap(b: Boxes) -> Boxes:
        rows = np.concatenate([np.repeat(np.flatnonzero(b.frame == f), len(new_index[f])) for f in range(n)])
        newf = np.concatenate([np.tile(new_index[f], int((b.frame == f).sum())) for f in range(n)])
        out = b.take(rows)
        out.frame = newf.astype(np.int64)
        return out

    _, pred = _model(n, seed=0)
    rgt, rpred = remap(gt), remap(pred)
    rfids = [f"r{fids[f].split('/')[0]}_{j}/{j}" for j, f in enumerate(frames)]
    t0 = time.perf_counter()
    evaluate_variant(rpred, rgt, rfids, cfg, {})
    t_direct = time.perf_counter() - t0
    t_rematch = t_direct * args.resamples * 2 * args.seeds
    print(f"{args.segments} segments x {args.frames_per_segment} frames, {len(gt.frame)} GTs, {len(pred.frame)} "
          f"predictions per run; 2 models x {args.seeds} seeds; {args.resamples} resamples")
    print(f"  eval once per run (writes the counts)  {t_eval:8.2f} s")
    per_resample = 1e3 * t_boot / args.resamples
    print(f"  bootstrap (sums of counts)             {t_boot:8.2f} s  ({per_resample:.2f} ms/resample)")
    print(f"  re-match every resample (estimated)    {t_rematch:8.1f} s  ({t_direct:.2f} s per evaluation)")
    print(f"  ratio re-match / bootstrap             {t_rematch / t_boot:8.1f}x")
    for k, iv in res.items():
        print(f"  {k:20s} B - A = {iv.estimate:+.4f}  95% [{iv.low:+.4f}, {iv.high:+.4f}]")


if __name__ == "__main__":
    main()
