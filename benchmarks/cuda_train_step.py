"""Training step time and peak GPU memory of the paper configs on full-resolution frames.

Usage: .venv/bin/python benchmarks/cuda_train_step.py [--configs voxel_detr_wod conquer_wod]
       [--frames 4] [--steps 6] [--batch-size 2] [--device cuda] [--amp config|on|off|both] [--work DIR]

Synthesizes one segment of the ``full`` preset (real WOD resolution), prepares it with the
first config's voxel grid, and trains each config in this process for ``--steps`` steps,
in the config's precision (the paper configs: fp32, as the released code) or with AMP on /
off, or both one after the other (the ratio is AMP's speed-up); prints the median step time
after the first two (warm-up) and the peak memory torch allocated. ``--device cpu`` checks the script itself
where no GPU is present (tiny configs advised). CUDA unverified until it has run on one.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.config import load_config, replace_train  # noqa: E402
from conquer.data.prepare import prepare  # noqa: E402
from conquer.synth import PRESETS, synthesize  # noqa: E402
from conquer.train.trainer import Trainer, TrainOptions  # noqa: E402

WARMUP_STEPS = 2


def train_steps(config: str, cache: Path, runs: Path, steps: int, batch_size: int, device: str,
                amp: bool | None = None) -> tuple[float, float]:
    """(median seconds per step after the warm-up, peak allocated GiB; nan on CPU); ``amp``
    None keeps the config's precision."""
    cfg = load_config(ROOT / "configs" / f"{config}.toml")
    cfg = replace_train(cfg, batch_size=batch_size, workers=2, amp=cfg.train.amp if amp is None else amp)
    stamps: list[float] = []
    run_dir = runs / f"{config}-amp{int(cfg.train.amp)}"
    trainer = Trainer(cfg, TrainOptions(cache=cache, run_dir=run_dir, max_steps=steps, device=device),
                      on_step=lambda info: stamps.append(time.perf_counter()))
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    trainer.run()
    times = [b - a for a, b in zip(stamps[WARMUP_STEPS - 1:], stamps[WARMUP_STEPS:])]
    peak = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else float("nan")
    return (statistics.median(times) if times else float("nan")), peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["voxel_detr_wod", "conquer_wod"])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--preset", default="full", choices=sorted(PRESETS))
    ap.add_argument("--amp", default="config", choices=["config", "on", "off", "both"])
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    args = ap.parse_args()
    if args.steps <= WARMUP_STEPS:
        sys.exit(f"--steps must exceed the {WARMUP_STEPS} warm-up steps")
    work = args.work or Path(tempfile.mkdtemp(prefix="conquer-cuda-step-"))
    synthesize(work / "raw", segments=1, frames=args.frames, preset=PRESETS[args.preset], seed=3)
    prepare(work / "raw", work / "cache", split="train", cfg=load_config(ROOT / "configs" / f"{args.configs[0]}.toml"))
    name = torch.cuda.get_device_name() if args.device == "cuda" else "CPU"
    print(f"{name}: {args.frames} {args.preset} frames, batch {args.batch_size}, {args.steps} steps "
          f"(median after {WARMUP_STEPS} warm-up)")
    modes = {"config": [None], "on": [True], "off": [False], "both": [False, True]}[args.amp]
    for config in args.configs:
        for amp in modes:
            step_s, peak = train_steps(config, work / "cache" / "train", work / "runs", args.steps, args.batch_size,
                                       args.device, amp)
            label = "config's precision" if amp is None else ("AMP" if amp else "fp32")
            print(f"  {config:22s} {label:18s} {step_s:7.3f} s/step   peak memory {peak:6.2f} GiB")


if __name__ == "__main__":
    main()
