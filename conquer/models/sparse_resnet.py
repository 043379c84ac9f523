"""Sparse 3D ResNet backbone of Voxel-DETR / ConQueR, with dense BEV outputs.

Layout (ResNet-18 with sparse convs, as the released code's ``SparseResNet``, EFG
``efg/modeling/backbones/sparse_net.py:79-413``):

* **stem**: one conv + BN + ReLU per entry of ``stem_channels`` (code: 5 -> 16 -> 16 -> 32);
  with ``stem_stride = 2`` (code) the first one is a strided ``SparseConv3d(k=3, stride=2)``
  (x, y *and* z), the others ``SubMConv3d(k=3)``;
* **stages** ``res2, res3, ...`` with ``stage_channels`` (code: 64 / 128 / 256): stage ``i``
  runs at xy stride ``stem_stride * 2 ** (i + 1)`` (code: 4 / 8 / 16, Fig. 2's 1/4, 1/8,
  1/16 maps). Its first :class:`SparseBasicBlock` is strided (a strided conv in the main
  branch and a strided conv + BN shortcut), the others keep the sites (submanifold);
* per returned stage, a **z-reducing** ``SparseConv3d(k=(3, 1, 1), stride=(2, 1, 1))`` +
  BN + ReLU (code: ``sparse_net.py:286-294``) halves the height before it is folded into
  channels (``[B, C, D, H, W] -> [B, C * D, H, W]``) for the 2D neck
  (:class:`conquer.models.bev_fpn.BEVFPN`).

The sparse grid is one voxel taller than the voxel grid (``z_pad``, code and OpenPCDet:
``sparse_shape = grid[::-1] + [1, 0, 0]``, ``sparse_net.py:298``), which is what makes the
code's folded channels 6 x 64, 3 x 128, 2 x 256 at the paper's 40 voxels of height.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

import torch
from torch import Tensor, nn

from conquer.ops.sparse_backend import BACKEND, spconv  # spconv or spconv-triton; one clear error without either

#: Makes the BN of ``channels`` features: BN on the [V, C] feature matrix of a sparse tensor.
Norm = Callable[[int], nn.Module]


def _conv_bn_relu(cin: int, cout: int, stride: int, indice_key: str, norm: Norm) -> spconv.SparseSequential:
    # No conv bias: the following BN has its own shift.
    conv = (spconv.SparseConv3d(cin, cout, 3, stride=2, padding=1, bias=False) if stride == 2 else
            spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=indice_key))
    return spconv.SparseSequential(conv, norm(cout), nn.ReLU(inplace=True))


def conv_out_size(size: int, kernel: int = 3, stride: int = 2, padding: int = 1) -> int:
    """Output length of a convolution along one axis (the formula spconv and torch use)."""
    return (size + 2 * padding - kernel) // stride + 1


class SparseBasicBlock(spconv.SparseModule):
    """ResNet BasicBlock on a sparse tensor: ``relu(shortcut(x) + bn(conv(relu(bn(conv(x))))))``.

    ``stride = 1`` (and ``cin == cout``): two submanifold convs and an identity shortcut
    (input and output share ``indices``). ``stride = 2`` (a stage's first block, code:
    ``sparse_net.py:122-167``): the first conv is a strided ``SparseConv3d`` and the
    shortcut a strided ``SparseConv3d`` + BN over the same input. Both strided convs
    produce the same output sites, so they run as one conv with ``2 * cout`` filters
    (the same parameters, one index build instead of two) whose outputs are split.
    """

    def __init__(self, cin: int, cout: int, stride: int, indice_key: str,
                 norm: Norm = nn.BatchNorm1d) -> None:
        super().__init__()
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride}")
        if stride == 1 and cin != cout:
            raise ValueError("an unstrided block keeps its channels (identity shortcut)")
        self.stride = stride
        self.cout = cout
        if stride == 2:
            self.conv1 = spconv.SparseConv3d(cin, 2 * cout, 3, stride=2, padding=1, bias=False)
            self.bn_short = norm(cout)
        else:
            self.conv1 = spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn1 = norm(cout)
        self.conv2 = spconv.SubMConv3d(cout, cout, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn2 = norm(cout)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: spconv.SparseConvTensor) -> spconv.SparseConvTensor:
        out = self.conv1(x)
        if self.stride == 2:
            main, short = out.features[:, : self.cout], out.features[:, self.cout :]
            identity = self.bn_short(short)
        else:
            main, identity = out.features, x.features
        out = out.replace_feature(self.relu(self.bn1(main)))
        out = self.conv2(out)
        return out.replace_feature(self.relu(self.bn2(out.features) + identity))


def _check_layout(stem_channels: Sequence[int], stage_channels: Sequence[int], blocks_per_stage: Sequence[int],
                  stem_stride: int) -> None:
    if len(stage_channels) != len(blocks_per_stage):
        raise ValueError(f"stage_channels ({len(stage_channels)}) and blocks_per_stage ({len(blocks_per_stage)}) "
                         "differ in length")
    if not stage_channels or not stem_channels:
        raise ValueError("need at least one stem layer and one stage")
    if any(n < 1 for n in blocks_per_stage):
        raise ValueError(f"every stage needs at least one block, got {list(blocks_per_stage)}")
    if stem_stride not in (1, 2):
        raise ValueError(f"stem_stride must be 1 or 2, got {stem_stride}")


def _stages(cin: int, stage_channels: Sequence[int], blocks_per_stage: Sequence[int], shape: tuple[int, ...],
            norm: Norm) -> tuple[list[spconv.SparseSequential], list[tuple[int, int, int]]]:
    """The stages (the first block of each strided) and each one's sparse grid shape (z, y, x)."""
    shapes: list[tuple[int, int, int]] = []
    stages: list[spconv.SparseSequential] = []
    for i, (c, n_blocks) in enumerate(zip(stage_channels, blocks_per_stage)):
        key = f"res{i + 2}"
        blocks = ([SparseBasicBlock(cin, c, 2, key, norm)]
                  + [SparseBasicBlock(c, c, 1, key, norm) for _ in range(n_blocks - 1)])
        stages.append(spconv.SparseSequential(*blocks))
        shape = tuple(conv_out_size(s) for s in shape)
        shapes.append(shape)  # type: ignore[arg-type]
        cin = c
    return stages, shapes


class SparseResNet3d(nn.Module):
    """Sparse 3D ResNet over a voxel grid, returning one dense BEV map per requested stage.

    Args:
        in_channels: voxel feature channels (5: mean x, y, z, intensity, elongation).
        stem_channels: output channels of the stem's convs (code: 16, 16, 32).
        stage_channels: channels of each stage (code: 64, 128, 256 = res2, res3, res4).
        blocks_per_stage: BasicBlocks per stage (ResNet-18: 2 each), the first strided.
        grid_size: voxel grid (nx, ny, nz), as :attr:`conquer.config.VoxelConfig.grid_size`.
        out_strides: BEV strides to return (each a stage stride); ``None`` returns every
            stage. Stages up to the coarsest returned one run (a later stage needs the
            earlier ones; coarser ones would feed nothing); only the returned ones get
            their z-reducing conv and are made dense.
        stem_stride: 2 (code: the stem's first conv is strided) or 1 (every stem conv
            submanifold, so the first stage is at stride 2).
        z_pad: extra voxel rows on top of the sparse grid (code: 1).
        z_reduce: the code's z-halving conv before the height is folded into channels.
        bn_eps, bn_momentum: of every BatchNorm (code: torch's 1e-5 / 0.1).

    Attributes:
        strides: xy stride of each stage, ``(4, 8, 16)`` in the code's layout.
        spatial_shapes: sparse grid shape (D, H, W) = (z, y, x) of each stage's output.
        out_channels: ``{stride: C * D'}`` channels of each returned BEV map (D' the height
            after the z-reducing conv).
    """

    def __init__(
        self,
        in_channels: int = 5,
        stem_channels: Sequence[int] = (16, 16, 32),
        stage_channels: Sequence[int] = (64, 128, 256),
        blocks_per_stage: Sequence[int] = (2, 2, 2),
        grid_size: Sequence[int] = (1504, 1504, 40),
        out_strides: Sequence[int] | None = None,
        stem_stride: int = 2,
        z_pad: int = 1,
        z_reduce: bool = True,
        bn_eps: float = 1e-5,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__()
        _check_layout(stem_channels, stage_channels, blocks_per_stage, stem_stride)
        nx, ny, nz = (int(g) for g in grid_size)
        self.in_channels = in_channels
        self.grid_size = (nx, ny, nz)
        self.sparse_shape = (nz + z_pad, ny, nx)
        self.strides: tuple[int, ...] = tuple(stem_stride * 2 ** (i + 1) for i in range(len(stage_channels)))
        self.out_strides: tuple[int, ...] = tuple(self.strides if out_strides is None else out_strides)
        bad = [s for s in self.out_strides if s not in self.strides]
        if bad:
            raise ValueError(f"out_strides {bad} not among the stage strides {self.strides}")

        norm: Norm = partial(nn.BatchNorm1d, eps=bn_eps, momentum=bn_momentum)
        layers: list[nn.Module] = []
        cin = in_channels
        for i, c in enumerate(stem_channels):
            layers.append(_conv_bn_relu(cin, c, stem_stride if i == 0 else 1, "stem", norm))
            cin = c
        self.stem = spconv.SparseSequential(*layers)

        shape = self.sparse_shape if stem_stride == 1 else tuple(conv_out_size(s) for s in self.sparse_shape)
        stages, shapes = _stages(cin, stage_channels, blocks_per_stage, shape, norm)
        self.stages = nn.ModuleList(stages)
        self.stage_channels = tuple(int(c) for c in stage_channels)
        self.spatial_shapes: tuple[tuple[int, int, int], ...] = tuple(shapes)
        # Keys are strings because nn.ModuleDict needs them.
        self.z_reduce = nn.ModuleDict({
            str(s): spconv.SparseSequential(
                spconv.SparseConv3d(c, c, (3, 1, 1), stride=(2, 1, 1), padding=(1, 0, 0), bias=False),
                norm(c), nn.ReLU(inplace=True))
            for s, c in zip(self.strides, self.stage_channels) if z_reduce and s in self.out_strides
        })
        heights = {s: conv_out_size(d) if str(s) in self.z_reduce else d
                   for s, (d, _, _) in zip(self.strides, self.spatial_shapes)}
        self.out_channels: dict[int, int] = {
            s: c * heights[s] for s, c in zip(self.strides, self.stage_channels) if s in self.out_strides
        }

    def forward(self, voxel_features: Tensor, voxel_coords: Tensor, batch_size: int) -> dict[int, Tensor]:
        """Run the backbone on a batch of voxels.

        Args:
            voxel_features: [V, in_channels] float voxel features (all samples stacked).
            voxel_coords: [V, 4] int (batch index, z, y, x); cast to int32 for spconv.
            batch_size: B, the number of samples (samples without voxels are allowed).

        Returns:
            ``{stride: bev}`` for each of :attr:`out_strides`, ascending, with ``bev`` a
            [B, out_channels[stride], H_s, W_s] tensor (channel index ``c * D' + d``), H_s,
            W_s the y, x sizes of :attr:`spatial_shapes`. Sites without voxels are exactly
            zero, so a sample without voxels gets an all-zero map.
        """
        BACKEND.check_device(voxel_features.device)
        if voxel_features.shape[0] == 0:
            # spconv's strided conv asserts on empty inputs; nothing is active, so the
            # dense maps are zeros (and no parameter takes part).
            return {
                s: voxel_features.new_zeros((batch_size, self.out_channels[s], *self.spatial_shapes[i][1:]))
                for i, s in enumerate(self.strides)
                if s in self.out_strides
            }
        x = spconv.SparseConvTensor(
            voxel_features, voxel_coords.to(torch.int32).contiguous(), list(self.sparse_shape), batch_size
        )
        x = self.stem(x)
        out: dict[int, Tensor] = {}
        for stride, stage in zip(self.strides, self.stages):
            x = stage(x)
            if stride in self.out_strides:
                y = self.z_reduce[str(stride)](x) if str(stride) in self.z_reduce else x
                dense = y.dense()  # [B, C, D', H, W]
                b, c, d, h, w = dense.shape
                out[stride] = dense.reshape(b, c * d, h, w)  # fold height into channels
            if stride >= max(self.out_strides):
                break  # coarser stages would feed nothing returned
        return out
