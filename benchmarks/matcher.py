"""The Hungarian matcher's GIoU cost: pairwise (each box's corners once) vs elementwise pairs.

Usage: .venv/bin/python benchmarks/matcher.py [--queries 4096] [--gts 30] [--repeats 5]
       [--device cpu|cuda]

The matcher scores every query against every GT. The encoder head's queries are all
BEV cells (4096 for the tiny config, 35k for the paper's), so this N x M cost is the
largest part of the loss. ``pairwise_giou_3d`` computes each box's BEV corners and axes
once; the baseline is the elementwise ``giou_3d`` on the N x M repeated pairs (what the
pairwise function did before). Both are timed on the same random boxes, interleaved
``--repeats`` times (medians); prints ms, the ratio and the largest difference. CUDA path
written, unverified (no GPU lent).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.ops.giou import giou_3d, pairwise_giou_3d  # noqa: E402


def _boxes(n: int, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    u = torch.rand(n, 7, generator=generator, dtype=torch.float64)
    scale = torch.tensor([80.0, 80.0, 2.0, 4.5, 2.0, 1.8, 6.28], dtype=torch.float64)
    shift = torch.tensor([-40.0, -40.0, 0.0, 0.4, 0.4, 1.0, -3.14], dtype=torch.float64)
    return (u * scale + shift).to(device)


def _elementwise(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    n, m = len(a), len(b)
    ia = torch.arange(n, device=a.device).repeat_interleave(m)
    ib = torch.arange(m, device=a.device).repeat(n)
    return giou_3d(a[ia], b[ib], "rotated")[0].reshape(n, m)


def _time(fn, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--gts", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = ap.parse_args()
    device = torch.device(args.device)
    g = torch.Generator().manual_seed(0)
    a, b = _boxes(args.queries, g, device), _boxes(args.gts, g, device)
    diff = (pairwise_giou_3d(a, b) - _elementwise(a, b)).abs().max().item()
    new, old = [], []
    for _ in range(args.repeats):
        new.append(_time(lambda: pairwise_giou_3d(a, b), device))
        old.append(_time(lambda: _elementwise(a, b), device))
    t_new, t_old = statistics.median(new) * 1e3, statistics.median(old) * 1e3
    print(f"{args.queries} x {args.gts} GIoU costs on {device} ({torch.get_num_threads()} threads), "
          f"median of {args.repeats}:")
    print(f"  pairwise     {t_new:8.1f} ms")
    print(f"  elementwise  {t_old:8.1f} ms   (baseline)")
    print(f"  ratio elementwise / pairwise: {t_old / t_new:.2f}x; max |difference| {diff:.1e}")


if __name__ == "__main__":
    main()
