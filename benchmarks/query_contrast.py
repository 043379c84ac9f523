"""What Query Contrast costs: ConQueR vs Voxel-DETR, training step and inference, one run.

Usage: .venv/bin/python benchmarks/query_contrast.py [--cache data/demo/cache/train]
       [--baseline configs/voxel_detr_tiny.toml] [--conquer configs/conquer_tiny.toml]
       [--device cpu|cuda] [--steps 10] [--repeats 3]

Both models train on the same pre-loaded batches (the trainer's own step: forward, losses,
backward, optimiser, EMA update) and predict on the same batches; the two are interleaved
``--repeats`` times and the median of each is kept, so machine load hits both alike.
Prints ms/step and ms/frame and the ratios ConQueR / Voxel-DETR (targets: training
<= 1.3x, inference 1.00 +/- noise). CUDA path written, unverified (no GPU lent).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.config import load_config, replace_train  # noqa: E402
from conquer.train.trainer import Trainer, TrainOptions, to_device  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time(fn, device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default=str(ROOT / "configs" / "voxel_detr_tiny.toml"))
    ap.add_argument("--conquer", default=str(ROOT / "configs" / "conquer_tiny.toml"))
    ap.add_argument("--cache", default=str(ROOT / "data" / "demo" / "cache" / "train"))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if not Path(args.cache).exists():
        sys.exit(f"{args.cache} not found: run `make demo` first (or pass --cache)")
    with tempfile.TemporaryDirectory() as tmp:
        trainers = {}
        for name, path in (("Voxel-DETR", args.baseline), ("ConQueR", args.conquer)):
            cfg = replace_train(load_config(path), workers=0)
            trainers[name] = Trainer(cfg, TrainOptions(cache=Path(args.cache), run_dir=Path(tmp) / name,
                                                       device=args.device, max_steps=100 * args.steps))
        first = next(iter(trainers.values()))
        batches = list(itertools.islice(iter(first._loader(epoch=0, start=0)), args.steps))
        frames = sum(len(b["frame_ids"]) for b in batches)
        for t in trainers.values():  # warm-up
            t.train_step(batches[0])
        times: dict[str, dict[str, list[float]]] = {n: {"train": [], "infer": []} for n in trainers}
        for _ in range(args.repeats):
            for name, t in trainers.items():
                times[name]["train"].append(_time(lambda: [t.train_step(b) for b in batches], t.device))
                t.model.eval()
                with torch.no_grad():
                    times[name]["infer"].append(_time(
                        lambda: [t.model.predict(to_device(b, t.device), max_detections=300) for b in batches],
                        t.device))
                t.model.train()
    med = {n: {k: statistics.median(v) for k, v in d.items()} for n, d in times.items()}
    print(f"batch {first.cfg.train.batch_size}, {args.steps} steps x {args.repeats} repeats, device {first.device} "
          f"({torch.get_num_threads()} threads)")
    for name, m in med.items():
        print(f"{name:11s} train {1000 * m['train'] / args.steps:7.0f} ms/step   "
              f"infer {1000 * m['infer'] / frames:6.0f} ms/frame")
    base, qc = med["Voxel-DETR"], med["ConQueR"]
    print(f"ratios      train {qc['train'] / base['train']:.2f}x (target <= 1.3)   "
          f"infer {qc['infer'] / base['infer']:.2f}x (target 1.00)")


if __name__ == "__main__":
    main()
