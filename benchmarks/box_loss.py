"""One-frame overfit of the paper structure at reduced width, with the paper configs'
box coding: L1 (the code) vs smooth L1 with beta 1/9 on the range-normalised codes.

Usage: .venv/bin/python benchmarks/box_loss.py [--steps 300]

The paper configs regress range-normalised codes (centre and size as fractions of the
150.4 m / 6 m range). A 1 m centre error is then 0.0066 in code units, deep inside smooth
L1's quadratic zone at beta 1/9 (gradient 0.06 of L1's), so smooth L1 barely pulls boxes
into place. The model here is the paper configs' layout (strided stem, res2-4, z-reducing
convs, BN FPN, GroupNorm projection, top-k queries, the code's heading code, code-space
centres and sizes, weights 1 / 4 / 2, rotated GIoU) at the tiny config's widths and voxel
grid, trained on one demo-preset frame; both runs share seed and recipe, and only
``model.loss.box_loss`` differs. Prints the WOD L2 mAP on that frame for each.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.config import load_config  # noqa: E402
from conquer.data.prepare import prepare  # noqa: E402
from conquer.synth import PRESETS, synthesize  # noqa: E402
from conquer.train.overfit import overfit_one_frame  # noqa: E402

# The paper configs' box coding and loss settings (voxel_detr_wod.toml), on the tiny model.
PAPER_LOSS = {
    "model.loss.size_regression": "code", "model.loss.centre_regression": "code",
    "model.loss.heading_regression": "code", "model.loss.bbox_weight": 4.0, "model.loss.giou_mode": "rotated",
    "model.loss.smooth_l1_beta": 1.0 / 9.0, "model.transformer.proposal_selection": "topk",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="conquer-boxloss-"))
    base = load_config(ROOT / "configs" / "voxel_detr_tiny.toml")
    synthesize(work / "raw", segments=1, frames=1, preset=PRESETS["demo"], seed=1)
    prepare(work / "raw", work / "cache", split="val", cfg=base)
    for loss in ("smooth_l1", "l1"):
        cfg = load_config(ROOT / "configs" / "voxel_detr_tiny.toml", {**PAPER_LOSS, "model.loss.box_loss": loss})
        m = overfit_one_frame(cfg, work / "cache" / "val", work / loss, steps=args.steps)
        l2 = m["LEVEL_2"]
        per_class = {k: l2[k] and round(l2[k]["AP"], 3) for k in ("Vehicle", "Pedestrian", "Cyclist")}
        print(f"box_loss = {loss!r:12s} L2 mAP {l2['mAP']:.3f} {json.dumps(per_class)} "
              f"({m['num_gt']} GTs, {args.steps} steps)")


if __name__ == "__main__":
    main()
