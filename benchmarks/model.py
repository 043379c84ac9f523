"""Forward latency of Voxel-DETR on one paper-range synthetic frame, split by stage.

Usage: .venv/bin/python benchmarks/model.py [--config configs/voxel_detr_wod.toml] [--device cpu|cuda]
       [--preset full] [--repeat 2]

Synthesizes one frame of the given preset (``full``: real WOD resolution, 75 m scenes),
voxelizes it with the config's voxel grid, and times backbone (+ FPN), encoder (+
proposals) and decoder separately (CUDA: synchronised). The CUDA path is written but
unverified here (no GPU is lent to this project).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.config import load_config  # noqa: E402
from conquer.data.dataset import Sample, collate  # noqa: E402
from conquer.data.voxelize import voxelize  # noqa: E402
from conquer.models.voxel_detr import VoxelDETR, count_parameters  # noqa: E402
from conquer.wod.frame import decode_frame  # noqa: E402
from conquer.wod.synth_presets import PRESETS  # noqa: E402
from conquer.wod.synthetic import make_lidars, make_scene, render_frame, segment_name  # noqa: E402


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "voxel_detr_wod.toml"))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--preset", default="full")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda: no CUDA device here")
    cfg = load_config(args.config)
    preset = PRESETS[args.preset]
    rng = np.random.default_rng(0)
    name = segment_name(rng)
    record, _ = render_frame(make_scene(preset, rng, name), make_lidars(preset), name, 0, 10**15, preset, rng)
    fd = decode_frame(record, cfg.voxel.returns)
    vox = voxelize(fd.points, cfg.voxel)
    sample = Sample("bench/0", vox.coords, vox.features, np.zeros((0, 7), np.float32), np.zeros(0, np.int64))
    model = VoxelDETR(cfg).to(args.device).eval()
    batch = collate([sample], model.coder)
    batch["voxel_coords"] = batch["voxel_coords"].to(args.device)
    batch["voxel_features"] = batch["voxel_features"].to(args.device)
    print(f"{args.config}: {count_parameters(model)['total'] / 1e6:.1f} M parameters; frame: {len(fd.points)} points, "
          f"{len(vox)} voxels; device {args.device} ({torch.get_num_threads()} threads)")
    times: dict[str, list[float]] = {"backbone+fpn": [], "encoder+proposals": [], "decoder": []}
    with torch.no_grad():
        for _ in range(args.repeat):
            _sync(args.device)
            t0 = time.perf_counter()
            bev = model.bev(batch)
            _sync(args.device)
            t1 = time.perf_counter()
            memory, enc = model.proposals(bev)
            _, ref, cls_part = model.queries(memory, enc)  # the config's selection (top-k / NMS)
            _sync(args.device)
            t2 = time.perf_counter()
            model.decode(memory, ref, cls_part)
            _sync(args.device)
            t3 = time.perf_counter()
            for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                times[key].append(dt)
    best = {k: min(v) for k, v in times.items()}
    for k, v in best.items():
        print(f"{k:20s} {v * 1000:9.1f} ms")
    print(f"{'total':20s} {sum(best.values()) * 1000:9.1f} ms   (best of {args.repeat}; BEV {tuple(bev.shape[-2:])})")


if __name__ == "__main__":
    main()
