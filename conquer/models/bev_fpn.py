"""RetinaNet-style FPN over the backbone's BEV maps, returning one level.

Voxel-DETR decodes from a single BEV map: the stride-8 one (their "P3"); the "wide"
variant uses stride 4. So the FPN only builds the levels from ``out_stride`` upward:
for each a 1x1 lateral conv, then the top-down path (nearest 2x upsampling + add) from
the coarsest level down to ``out_stride``, and one 3x3 output conv on that level. Finer
maps are never touched, which matters because they are the big ones.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch.nn.functional as F
from torch import Tensor, nn


class BEVFPN(nn.Module):
    """Feature pyramid over BEV maps of strides ``in_strides``, output at ``out_stride``.

    Args:
        in_channels: channels of each input map, in the order of ``in_strides``
            (e.g. ``[backbone.out_channels[s] for s in in_strides]``).
        in_strides: strides of the input maps (ascending powers of two).
        out_channels: channels of the laterals and of the output map (256 in the paper).
        out_stride: the level returned; must be one of ``in_strides``. Levels with
            stride >= ``out_stride`` get laterals; finer ones are ignored.
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        in_strides: Sequence[int] = (1, 2, 4, 8),
        out_channels: int = 256,
        out_stride: int = 8,
    ) -> None:
        super().__init__()
        if len(in_channels) != len(in_strides):
            raise ValueError(f"in_channels ({len(in_channels)}) and in_strides ({len(in_strides)}) differ in length")
        if list(in_strides) != sorted(set(in_strides)):
            raise ValueError(f"in_strides must be strictly ascending, got {list(in_strides)}")
        if out_stride not in in_strides:
            raise ValueError(f"out_stride {out_stride} not among in_strides {list(in_strides)}")
        used = [(s, c) for s, c in zip(in_strides, in_channels) if s >= out_stride]
        self.strides: tuple[int, ...] = tuple(s for s, _ in used)  # levels used, fine to coarse
        self.out_stride = out_stride
        self.out_channels = out_channels
        # Keys are strings because nn.ModuleDict needs them; one lateral per used level.
        self.lateral = nn.ModuleDict({str(s): nn.Conv2d(c, out_channels, 1) for s, c in used})
        # Only the returned level is smoothed: the other levels' 3x3 convs would be unused.
        self.output = nn.Conv2d(out_channels, out_channels, 3, padding=1)

    def forward(self, feats: Mapping[int, Tensor]) -> Tensor:
        """Fuse the maps into one at ``out_stride``.

        Args:
            feats: ``{stride: [B, C_s, H_s, W_s]}``, at least the strides >= ``out_stride``
                (as :class:`~conquer.models.sparse_resnet.SparseResNet3d` returns).

        Returns:
            [B, out_channels, H_o, W_o], the size of ``feats[out_stride]``.
        """
        missing = [s for s in self.strides if s not in feats]
        if missing:
            raise KeyError(f"BEVFPN needs the maps of strides {missing}")
        top = self.lateral[str(self.strides[-1])](feats[self.strides[-1]])
        for s in reversed(self.strides[:-1]):
            lat = self.lateral[str(s)](feats[s])
            # Upsample to the finer map's size rather than by exactly 2: the backbone's
            # sizes are ceil(n / 2) per level, so an odd size would not round-trip.
            top = lat + F.interpolate(top, size=lat.shape[-2:], mode="nearest")
        return self.output(top)
