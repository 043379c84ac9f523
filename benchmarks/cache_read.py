"""What verifying parquet page checksums costs the readers: frames/s of reading every frame of
a prepared split, and of the training loader (read + GT-Aug + augmentation + voxelize), with
page checksum verification on and off, in turns on the same split.

Usage: .venv/bin/python benchmarks/cache_read.py [--cache data/demo/cache/train] [--rounds 3]

The split must have been prepared by a version that writes page checksums (a split prepared
before reads the same either way: pyarrow verifies only pages that carry a CRC).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import conquer.data.cache as cache_mod  # noqa: E402
from conquer.config import load_config  # noqa: E402
from conquer.data.cache import CacheSplit  # noqa: E402


def _read_all(split: Path) -> float:
    cache = CacheSplit(split)
    t0 = time.perf_counter()
    for _ in cache.iter_frames():
        pass
    return len(cache) / (time.perf_counter() - t0)


def _loader(split: Path, batches: int) -> float:
    from conquer.config import replace_train
    from conquer.train.trainer import Trainer, TrainOptions

    cfg = replace_train(load_config(ROOT / "configs" / "voxel_detr_tiny.toml"), workers=0)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, TrainOptions(cache=split, run_dir=Path(tmp) / "b", max_steps=10 ** 6, threads=1))
        t0 = time.perf_counter()
        n = sum(len(b["frame_ids"]) for b in itertools.islice(iter(trainer._loader(epoch=0, start=0)), batches))
        return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default=str(ROOT / "data" / "demo" / "cache" / "train"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batches", type=int, default=40)
    args = ap.parse_args()
    split = Path(args.cache)
    if not split.exists():
        sys.exit(f"{split} not found: run `make demo` first (or pass --cache)")
    results: dict[tuple[str, bool], list[float]] = {}
    for _ in range(args.rounds):
        for verify in (False, True):
            cache_mod.VERIFY_PAGES = verify
            results.setdefault(("read", verify), []).append(_read_all(split))
            results.setdefault(("loader", verify), []).append(_loader(split, args.batches))
    print(f"{split}: median frames/s over {args.rounds} turns each (verification off / on)")
    for kind in ("read", "loader"):
        off, on = (statistics.median(results[(kind, v)]) for v in (False, True))
        print(f"{kind:7s} off {off:8.2f}   on {on:8.2f}   on / off {on / off:5.3f}")


if __name__ == "__main__":
    main()
