"""What a built Voxel-DETR looks like, stage by stage, and the paper's structural checks.

``python -m conquer.models.structure configs/voxel_detr_wod.toml ...`` prints, per config,
the backbone's stage strides and channels, the maps the neck fuses and the level it
decodes, and exits 1 if a model breaks the paper's layout (Fig. 2: 1/4, 1/8, 1/16 maps
into the FPN; Sec. 4: one fused level into the transformer): a stage at stride 1, a
coarsest stage other than 16, or a neck output fed by a single pyramid level.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from torch import nn


@dataclass(frozen=True)
class Structure:
    """The shape of a built model's backbone and neck."""

    stage_strides: tuple[int, ...]  # xy stride of each sparse stage
    stage_channels: tuple[int, ...]
    stage_shapes: tuple[tuple[int, int, int], ...]  # (z, y, x) after each stage
    neck_inputs: tuple[int, ...]  # the strides the neck fuses (top-down) into its output
    output_stride: int  # the level the transformer reads
    parameters: int

    def problems(self) -> list[str]:
        """Departures from the paper's layout (empty when there are none)."""
        out = []
        if min(self.stage_strides) < 2:
            out.append(f"a backbone stage runs at stride 1 (strides {self.stage_strides})")
        if max(self.stage_strides) != 16:
            out.append(f"the coarsest stage is at stride {max(self.stage_strides)}, not 16")
        if len(self.neck_inputs) < 2:
            out.append(f"the neck's output (stride {self.output_stride}) is fed by one level only")
        if self.output_stride not in self.neck_inputs:
            out.append(f"the output stride {self.output_stride} is not a fused level")
        return out


def describe(model: nn.Module) -> Structure:
    """The :class:`Structure` of a :class:`~conquer.models.detector.ConQueR`."""
    bb, fpn = model.backbone, model.fpn
    return Structure(tuple(bb.strides), tuple(bb.stage_channels), tuple(bb.spatial_shapes), tuple(fpn.strides),
                     int(fpn.out_stride), sum(p.numel() for p in model.parameters()))


def main(argv: list[str]) -> int:
    from conquer.config import load_config
    from conquer.errors import ConfigError
    from conquer.models.detector import ConQueR

    if not argv:
        print(__doc__.strip())
        return 2
    failed = False
    for path in argv:
        try:
            cfg = load_config(path)
        except ConfigError as exc:
            print(f"{path}: {exc}")
            return 2
        s = describe(ConQueR(cfg))
        stages = ", ".join(f"{c} ch @ 1/{st} {sh}"
                           for st, c, sh in zip(s.stage_strides, s.stage_channels, s.stage_shapes))
        print(f"{path}: stages {stages}; neck fuses 1/{', 1/'.join(map(str, s.neck_inputs))} into 1/{s.output_stride}; "
              f"{s.parameters / 1e6:.2f} M parameters")
        for problem in s.problems():
            failed = True
            print(f"  FAIL: {problem}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
