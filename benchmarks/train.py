"""Training throughput of a config (default: the tiny CPU config on the demo cache).

Usage: .venv/bin/python benchmarks/train.py [--cache data/demo/cache/train] [--config configs/voxel_detr_tiny.toml]
       [--device cpu|cuda] [--steps 20] [--batch-size 2] [--workers 2]

Measured in one run, on the same frames:
  data      frames/s of the loader alone (read + GT-Aug + flip/rotate/scale + voxelize + collate)
  step      frames/s of forward + losses + backward + optimiser step on pre-loaded batches
  train     frames/s of the two together, as `conquer train` runs them
and the ratios train / step (1.0 = the loader keeps up) and data / step. CUDA: timings
are synchronised and AMP follows the config; the CUDA path is written but unverified
(no GPU is lent to this project).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.config import load_config  # noqa: E402
from conquer.train.trainer import TrainOptions, Trainer, replace_train  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "voxel_detr_tiny.toml"))
    ap.add_argument("--cache", default=str(ROOT / "data" / "demo" / "cache" / "train"))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if not Path(args.cache).exists():
        sys.exit(f"{args.cache} not found: run `make demo` first (or pass --cache)")
    cfg = load_config(args.config)
    cfg = replace_train(cfg, workers=args.workers, **({"batch_size": args.batch_size} if args.batch_size else {}))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, TrainOptions(cache=Path(args.cache), run_dir=Path(tmp) / "bench", device=args.device,
                                            max_steps=10 * args.steps))
        bs = cfg.train.batch_size
        warm = 2
        for b in itertools.islice(iter(trainer._loader(epoch=5, start=0)), warm):  # warm-up, other frames
            trainer.train_step(b)
        # The same frames (epoch 0's first batches, same augmentation) for all three timings.
        t0 = time.perf_counter()
        batches = list(itertools.islice(iter(trainer._loader(epoch=0, start=0)), args.steps))
        data_s = time.perf_counter() - t0
        _sync(trainer.device)
        t0 = time.perf_counter()
        for b in batches:
            trainer.train_step(b)
        _sync(trainer.device)
        step_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for b in itertools.islice(iter(trainer._loader(epoch=0, start=0)), args.steps):
            trainer.train_step(b)
        _sync(trainer.device)
        train_s = time.perf_counter() - t0
    n = args.steps * bs
    data_fps = n / data_s
    step_fps, train_fps = n / step_s, n / train_s
    print(f"{cfg.name}: batch {bs}, {args.steps} steps, device {trainer.device} "
          f"({torch.get_num_threads()} threads), loader workers {args.workers}")
    print(f"data    {data_fps:8.2f} frames/s")
    print(f"step    {step_fps:8.2f} frames/s   ({1000 * step_s / args.steps:.0f} ms/step)")
    print(f"train   {train_fps:8.2f} frames/s")
    print(f"ratios  train/step {train_fps / step_fps:.2f}   data/step {data_fps / step_fps:.2f}")


if __name__ == "__main__":
    main()
