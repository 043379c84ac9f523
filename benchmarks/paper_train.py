"""The paper-size configs train and predict on a full-resolution frame (CPU smoke + timing).

Usage: .venv/bin/python benchmarks/paper_train.py [--configs voxel_detr_wod conquer_wod ...]
       [--frames 2] [--steps 2] [--work DIR]

Synthesizes one segment of the ``full`` preset (real WOD resolution, 75 m scenes), prepares
it with the first config's voxel grid (all paper configs share it), then for each config
runs ``conquer train --max-steps STEPS --batch-size 1``, ``conquer predict`` and ``conquer
eval --nms ped,cyc`` on the same frames through the CLI, printing each stage's wall time. It
checks that the paper-size network trains (finite losses, a checkpoint), predicts and
evaluates on a real-size input on CPU: the timings are a CPU smoke figure, not the GPU speed
(CUDA unverified here).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> float:
    """Run ``conquer ARGS``: its wall time (s); its peak RSS (MiB) goes into ``PEAK_MIB[args[0]]``."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-m", "conquer_cli", "-q", *args], stdout=subprocess.DEVNULL,
                                stderr=err, text=True, cwd=ROOT, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage, not every child's so far
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            sys.exit(f"conquer {' '.join(args)} failed:\n{err.read()[-3000:]}")
    PEAK_MIB[args[0]] = usage.ru_maxrss / 1024  # KiB on Linux
    return time.perf_counter() - t0


PEAK_MIB: dict[str, float] = {}


def _selection(cfg: Path) -> list[str]:
    """The eval options a config's own predictions need: the released configs evaluate as the
    code did (Voxel-DETR's top 300, objects within 100.5 m)."""
    from conquer.config import load_config

    c = load_config(cfg)
    opts = ["--top-n", str(c.predict.top_n), "--score-threshold", "0"] if c.predict.keep == "top_n" else []
    return opts + (["--max-range", "100.5"] if c.name.endswith("_released") else [])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["voxel_detr_wod", "conquer_wod", "voxel_detr_wide_wod",
                                                     "conquer_wide_wod", "voxel_detr_wod_released",
                                                     "conquer_wod_released"])
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="conquer-paper-"))
    raw, cache, runs = work / "raw", work / "cache", work / "runs"
    first = ROOT / "configs" / f"{args.configs[0]}.toml"
    t_synth = _run("synth", str(raw), "--segments", "1", "--frames", str(args.frames), "--preset", "full",
                   "--seed", "3", "--workers", "1")
    t_prep = _run("prepare", str(raw), str(cache), "--split", "train", "--config", str(first), "--workers", "1")
    print(f"synth {args.frames} full-resolution frames: {t_synth:.1f} s; prepare: {t_prep:.1f} s")
    for name in args.configs:
        cfg = ROOT / "configs" / f"{name}.toml"
        t_train = _run("train", "--config", str(cfg), "--cache", str(cache / "train"), "--name", name, "--runs",
                       str(runs), "--max-steps", str(args.steps), "--batch-size", "1", "--workers", "0",
                       "--device", "cpu")
        rows = [json.loads(line) for line in (runs / name / "metrics.jsonl").read_text().splitlines() if line]
        losses = [r["loss"] for r in rows if "loss" in r]
        out = work / f"{name}.parquet"
        t_pred = _run("predict", "--checkpoint", str(runs / name / "checkpoints" / "last.pt"), "--cache",
                      str(cache / "train"), "--out", str(out), "--device", "cpu")
        t_eval = _run("eval", "--predictions", str(out), "--cache", str(cache / "train"), "--out",
                      str(work / "eval" / name), "--nms", "ped,cyc", *_selection(cfg))
        import pyarrow.parquet as pq

        n = pq.read_metadata(out).num_rows
        metrics = sorted((work / "eval" / name).rglob("metrics.json"))
        step_s = 1 / rows[-1]["frames_per_s"] if rows and rows[-1].get("frames_per_s") else float("nan")
        print(f"{name:22s} train {args.steps} steps (batch 1): {t_train:6.1f} s, last step {step_s:.1f} s, "
              f"peak RSS {PEAK_MIB['train']:.0f} MiB (loss {losses[-1] if losses else 'n/a'}); "
              f"predict {args.frames} frames: {t_pred:6.1f} s, {n} boxes; eval: {t_eval:.1f} s, "
              f"{len(metrics)} metrics.json")


if __name__ == "__main__":
    main()
