"""RetinaNet-style FPN over the backbone's BEV maps, returning one level.

Voxel-DETR decodes from a single BEV map: the stride-8 one (their "P3"); the "wide"
variant uses stride 4 ("P2"). So the FPN only builds the levels from ``out_stride``
upward: for each a 1x1 lateral conv (+ BN, as the released code's FPN with ``norm: BN``,
EFG ``efg/modeling/backbones/fpn.py:88-112``), then the top-down path (nearest 2x
upsampling + add) from the coarsest level down to ``out_stride``, and one 3x3 output
conv (+ BN) on that level: P3 = out(lat(res3) + up(lat(res4))), P2 = out(lat(res2) +
up(lat(res3) + up(lat(res4)))), as ``fpn.py:151-165``. The code also builds and runs the
other levels' output convs and a max-pooled P5, which nothing reads; finer maps than
``out_stride`` are never touched, which matters because they are the big ones.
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
        norm: ``"bn"`` (code: BatchNorm2d after every conv, convs without bias) or
            ``"none"`` (RetinaNet: convs with bias).
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        in_strides: Sequence[int] = (4, 8, 16),
        out_channels: int = 256,
        out_stride: int = 8,
        norm: str = "bn",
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
        if norm not in ("bn", "none"):
            raise ValueError(f"norm must be 'bn' or 'none', got {norm!r}")
        for a, b in zip(in_strides[:-1], in_strides[1:]):
            if b != 2 * a:
                raise ValueError(f"in_strides must double from level to level, got {list(in_strides)}")

        def conv(cin: int, kernel: int) -> nn.Module:
            layer = nn.Conv2d(cin, out_channels, kernel, padding=kernel // 2, bias=norm == "none")
            # Caffe2's xavier fill, as the code (fpn.py:105-106, c2_xavier_fill).
            nn.init.kaiming_uniform_(layer.weight, a=1)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)
            return nn.Sequential(layer, nn.BatchNorm2d(out_channels)) if norm == "bn" else layer

        # Keys are strings because nn.ModuleDict needs them; one lateral per used level.
        self.lateral = nn.ModuleDict({str(s): conv(c, 1) for s, c in used})
        # Only the returned level is smoothed: the other levels' 3x3 convs would be unused.
        self.output = conv(out_channels, 3)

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
