"""Forward latency of Voxel-DETR on one paper-range synthetic frame, split by stage, and
the parameter count by module beside the released code's model built from its config.

Usage: .venv/bin/python benchmarks/model.py [--config configs/voxel_detr_wod.toml] [--device cpu|cuda]
       [--preset full] [--repeat 2] [--params-only]

Synthesizes one frame of the given preset (``full``: real WOD resolution, 75 m scenes),
voxelizes it with the config's voxel grid, and times backbone (+ FPN + input projection),
encoder (+ proposals) and decoder separately (CUDA: synchronised). The CUDA path is
written but unverified here (no GPU is lent to this project).

The released code's counts (V2AI/EFG 421343e) are computed from its layer definitions
with the config's numbers, not by importing it (it needs its own package and CUDA ops):
``efg/modeling/backbones/sparse_net.py:79-413`` (stem, residual stages, z-reducing out
layers for res2, res3 and res4), ``fpn.py:71-131`` (BN laterals and outputs for every
level), ``playground/detection.3d/waymo/conquer/<exp>/voxel_detr.py:43-110`` (input
projection, contrast projector / predictor, EMA decoder copy), ``transformer.py:177-292``
(encoder / decoder layers), ``modules/box_attention.py:10-34``, ``heads.py:14-28``.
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
from conquer.frame_id import frame_rng  # noqa: E402
from conquer.models.detector import ConQueR, count_parameters  # noqa: E402
from conquer.synth import PRESETS, make_lidars, make_scene, render_frame, segment_name  # noqa: E402
from conquer.wod.frame import decode_frame  # noqa: E402


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _conv(cin: int, cout: int, taps: int, bias: bool = False) -> int:
    return cin * cout * taps + (cout if bias else 0)


def _mlp(din: int, hidden: int, dout: int, layers: int) -> int:
    dims = [din] + [hidden] * (layers - 1) + [dout]
    return sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))


def efg_parameter_counts(cfg) -> dict[str, int]:
    """Parameters by module of the released code's model with this config's numbers.

    Keys mirror :func:`count_parameters` where a module exists in both; ``"(ema)"`` marks
    the EMA decoder copy (not trained, counted apart as ``count_parameters`` counts ours).
    """
    b, t, m = cfg.model.backbone, cfg.model.transformer, cfg.model
    bn = 2  # affine BatchNorm / GroupNorm / LayerNorm: weight + bias per channel
    stem_in, out = 5, {}
    stem = _conv(stem_in, b.stem_channels[0], 27) + bn * b.stem_channels[0]
    for cin, cout in zip(b.stem_channels[:-1], b.stem_channels[1:]):
        stem += _conv(cin, cout, 27) + bn * cout
    backbone, cin = stem, b.stem_channels[-1]
    nz = cfg.voxel.grid_size[2] + b.z_pad
    heights = []
    d = (nz + 2 - 3) // 2 + 1  # after the strided stem
    for cout, blocks in zip(b.stage_channels, b.blocks_per_stage):
        # sparse_net.py:122-167: the first block strided, with a strided conv + BN shortcut.
        backbone += 2 * _conv(cin, cout, 27) + _conv(cout, cout, 27) + 3 * bn * cout
        backbone += (blocks - 1) * (2 * _conv(cout, cout, 27) + 2 * bn * cout)
        d = (d + 2 - 3) // 2 + 1
        heights.append((d + 2 - 3) // 2 + 1)  # after the z-reducing out layer
        cin = cout
    # sparse_net.py:285-294: a z-reducing out layer for every returned stage (res2-4).
    backbone += sum(_conv(c, c, 3) + bn * c for c in b.stage_channels)
    out["backbone"] = backbone
    fpn_in = [c * h for c, h in zip(b.stage_channels, heights)]
    c = b.fpn_channels
    # fpn.py:88-112: a BN lateral and a BN 3x3 output conv for every level (all built and run).
    out["fpn"] = sum(_conv(ci, c, 1) + bn * c + _conv(c, c, 9) + bn * c for ci in fpn_in)
    out["input_proj"] = _conv(c, t.d_model, 1, bias=True) + bn * t.d_model
    d_, h = t.d_model, t.num_heads
    points = t.box_points**2
    ffn = _mlp(d_, t.ffn_dim, d_, 2)

    def box_attention(variables: int) -> int:
        # box_attention.py:27-34: box and attention-weight projections, value / out projections.
        return (h * variables * d_ + h * variables) + (h * points * d_ + h * points) + 2 * (d_ * d_ + d_)

    out["encoder"] = t.encoder_layers * (box_attention(4) + ffn + 2 * bn * d_)
    mha = 3 * d_ * d_ + 3 * d_ + d_ * d_ + d_
    k = m.num_classes
    dec_layer = mha + box_attention(5) + _mlp(7 + k, d_, d_, 3) + ffn + 3 * bn * d_
    heads = t.decoder_layers * (_mlp(d_, d_, k, 3) + _mlp(d_, d_, 7, 3))
    out["decoder"] = t.decoder_layers * dec_layer + heads  # layers, box MLPs (query_pos) and heads
    out["enc_head"] = _mlp(d_, d_, 1, 3) + _mlp(d_, d_, 7, 3)
    if m.query_contrast.enabled:
        # voxel_detr.py:96-110: projector Linear(10, 256)-ReLU-Linear, predictor 256-256-256.
        out["contrast (trained)"] = _mlp(7 + k, 256, 256, 2) + _mlp(256, 256, 256, 2)
        out["contrast (ema)"] = t.decoder_layers * dec_layer + heads
    out["total"] = sum(v for key, v in out.items() if key != "total")
    return out


def print_parameter_table(cfg, model) -> None:
    """Ours by module beside the released code's (same config numbers)."""
    ours = count_parameters(model)
    if "query_contrast" in ours:
        ours["contrast (trained)"] = ours.pop("query_contrast")
    if "ema_decoder" in ours:
        ours["contrast (ema)"] = ours.pop("ema_decoder")
    efg = efg_parameter_counts(cfg)
    print(f"{'module':26s} {'ours':>12s} {'EFG':>12s}")
    for key in [k for k in ours if k != "total"] + [k for k in efg if k not in ours and k != "total"] + ["total"]:
        a = f"{ours[key]:,}" if key in ours else "-"
        b = f"{efg[key]:,}" if key in efg else "-"
        print(f"{key:26s} {a:>12s} {b:>12s}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "voxel_detr_wod.toml"))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--preset", default="full")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--params-only", action="store_true", help="print the parameter table and stop")
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda: no CUDA device here")
    cfg = load_config(args.config)
    if args.params_only:
        print(args.config)
        print_parameter_table(cfg, ConQueR(cfg))
        return
    preset = PRESETS[args.preset]
    rng = np.random.default_rng(0)
    name = segment_name(rng)
    record, _ = render_frame(make_scene(preset, rng, name), make_lidars(preset), name, 0, 10**15, preset, rng)
    fd = decode_frame(record, cfg.voxel.returns)
    vox = voxelize(fd.points, cfg.voxel, frame_rng(fd.frame_id))
    sample = Sample("bench/0", vox.coords, vox.features, np.zeros((0, 7), np.float32), np.zeros(0, np.int64))
    model = ConQueR(cfg).to(args.device).eval()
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
            model.decoder(memory, ref, cls_part)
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
