"""Sparse 3D ResNet backbone of Voxel-DETR / ConQueR, with dense BEV outputs.

Layout (ResNet-18 with sparse convs, as the released code):

* **stem** at stride 1: one ``SubMConv3d(k=3) + BN + ReLU`` per entry of
  ``stem_channels`` (default 5 -> 16 -> 32);
* **stage 0** at stride 1 with ``stage_channels[0]`` channels; every later stage ``i``
  starts with a strided ``SparseConv3d(k=3, stride=2, padding=1) + BN + ReLU`` (stride
  2 in x, y *and* z) and so runs at stride ``2**i``;
* each stage then has ``blocks_per_stage[i]`` :class:`SparseBasicBlock` s (two
  ``SubMConv3d(k=3)`` with BN, ReLU and an identity residual).

Every stage's sparse output is made dense and its height folded into channels
(``[B, C, D, H, W] -> [B, C * D, H, W]``), which is how the released code turns the 3D
features into BEV maps for the 2D neck (:class:`conquer.models.bev_fpn.BEVFPN`).

Submanifold convs of one stride share an ``indice_key``, so spconv builds the
neighbour index pairs once per stride and reuses them in every block.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

import conquer.ops.spconv_compat  # noqa: F401  (CPU fixes for spconv; must precede its use)
import spconv.pytorch as spconv


def _norm(channels: int) -> nn.BatchNorm1d:
    # OpenPCDet's sparse backbones: BN on the [V, C] feature matrix, eps 1e-3, momentum 0.01.
    return nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)


def _subm_bn_relu(cin: int, cout: int, indice_key: str) -> spconv.SparseSequential:
    # No conv bias: the following BN has its own shift.
    return spconv.SparseSequential(
        spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=indice_key),
        _norm(cout),
        nn.ReLU(inplace=True),
    )


def _down_bn_relu(cin: int, cout: int, indice_key: str) -> spconv.SparseSequential:
    return spconv.SparseSequential(
        spconv.SparseConv3d(cin, cout, 3, stride=2, padding=1, bias=False, indice_key=indice_key),
        _norm(cout),
        nn.ReLU(inplace=True),
    )


def conv_out_size(size: int, kernel: int = 3, stride: int = 2, padding: int = 1) -> int:
    """Output length of a convolution along one axis (the formula spconv and torch use)."""
    return (size + 2 * padding - kernel) // stride + 1


class SparseBasicBlock(spconv.SparseModule):
    """ResNet BasicBlock on a sparse tensor: ``relu(x + bn(subm(relu(bn(subm(x))))))``.

    Submanifold convs keep the active sites, so input and output share ``indices`` and
    the residual is a plain sum of the ``[V, C]`` feature matrices.
    """

    def __init__(self, channels: int, indice_key: str) -> None:
        super().__init__()
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn1 = _norm(channels)
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn2 = _norm(channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: spconv.SparseConvTensor) -> spconv.SparseConvTensor:
        identity = x.features
        out = self.conv1(x)
        out = out.replace_feature(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(self.relu(self.bn2(out.features) + identity))


class SparseResNet3d(nn.Module):
    """Sparse 3D ResNet over a voxel grid, returning one dense BEV map per stage.

    Args:
        in_channels: voxel feature channels (5: mean x, y, z, intensity, elongation).
        stem_channels: output channels of the stride-1 stem's SubMConv3d layers.
        stage_channels: channels of each stage; stage ``i`` runs at stride ``2**i``.
        blocks_per_stage: BasicBlocks per stage (ResNet-18: 2 each).
        grid_size: voxel grid (nx, ny, nz), as :attr:`conquer.config.VoxelConfig.grid_size`.
        out_strides: BEV strides to return (each a power of two, one per stage); ``None``
            returns every stage. All stages always run (so every parameter is used); only
            the dense maps are restricted, because densifying is the memory cost: at paper
            size the stride-1 map is 1280 x 1504 x 1504 floats (11.6 GB) per sample.

    Attributes:
        strides: xy stride of each stage, ``(1, 2, 4, 8)`` for four stages.
        spatial_shapes: sparse grid shape (D, H, W) = (z, y, x) of each stage.
        out_channels: ``{stride: C * D}`` channels of each returned BEV map.
    """

    def __init__(
        self,
        in_channels: int = 5,
        stem_channels: Sequence[int] = (16, 32),
        stage_channels: Sequence[int] = (32, 64, 128, 256),
        blocks_per_stage: Sequence[int] = (2, 2, 2, 2),
        grid_size: Sequence[int] = (1504, 1504, 40),
        out_strides: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if len(stage_channels) != len(blocks_per_stage):
            raise ValueError(
                f"stage_channels ({len(stage_channels)}) and blocks_per_stage ({len(blocks_per_stage)}) differ in length"
            )
        if not stage_channels or not stem_channels:
            raise ValueError("need at least one stem layer and one stage")
        nx, ny, nz = (int(g) for g in grid_size)
        self.in_channels = in_channels
        self.grid_size = (nx, ny, nz)
        self.strides: tuple[int, ...] = tuple(2**i for i in range(len(stage_channels)))
        self.out_strides: tuple[int, ...] = tuple(self.strides if out_strides is None else out_strides)
        bad = [s for s in self.out_strides if s not in self.strides]
        if bad:
            raise ValueError(f"out_strides {bad} not among the stage strides {self.strides}")

        # Stride 1: stem and stage 0 see the same active sites, so they share one key.
        layers: list[nn.Module] = []
        cin = in_channels
        for c in stem_channels:
            layers.append(_subm_bn_relu(cin, c, "subm1"))
            cin = c
        self.stem = spconv.SparseSequential(*layers)

        shapes = [(nz, ny, nx)]
        stages: list[spconv.SparseSequential] = []
        for i, (c, n_blocks) in enumerate(zip(stage_channels, blocks_per_stage)):
            stride = self.strides[i]
            key = f"subm{stride}"
            layers = []
            if i > 0:
                layers.append(_down_bn_relu(cin, c, f"spconv{stride}"))
                shapes.append(tuple(conv_out_size(s) for s in shapes[-1]))
            elif cin != c:
                # Stage 0 keeps the stride; a channel change needs a projection before the
                # identity residuals (absent in the default layout, where stem ends at 32).
                layers.append(_subm_bn_relu(cin, c, key))
            layers.extend(SparseBasicBlock(c, key) for _ in range(n_blocks))
            stages.append(spconv.SparseSequential(*layers))
            cin = c
        self.stages = nn.ModuleList(stages)
        self.stage_channels = tuple(int(c) for c in stage_channels)
        self.spatial_shapes: tuple[tuple[int, int, int], ...] = tuple(shapes)  # type: ignore[assignment]
        self.out_channels: dict[int, int] = {
            s: c * d for s, c, (d, _, _) in zip(self.strides, self.stage_channels, self.spatial_shapes)
        }

    def forward(self, voxel_features: Tensor, voxel_coords: Tensor, batch_size: int) -> dict[int, Tensor]:
        """Run the backbone on a batch of voxels.

        Args:
            voxel_features: [V, in_channels] float voxel features (all samples stacked).
            voxel_coords: [V, 4] int (batch index, z, y, x); cast to int32 for spconv.
            batch_size: B, the number of samples (samples without voxels are allowed).

        Returns:
            ``{stride: bev}`` for each of :attr:`out_strides`, ascending, with ``bev`` a
            [B, C_s * D_s, H_s, W_s] tensor (channel index ``c * D_s + d``), H_s, W_s the
            y, x sizes of :attr:`spatial_shapes`. Sites without voxels are exactly zero,
            so a sample without voxels gets an all-zero map.
        """
        if voxel_features.shape[0] == 0:
            # spconv's strided conv asserts on empty inputs; nothing is active, so the
            # dense maps are zeros (and no parameter takes part).
            return {
                s: voxel_features.new_zeros((batch_size, self.out_channels[s], *self.spatial_shapes[i][1:]))
                for i, s in enumerate(self.strides)
                if s in self.out_strides
            }
        nx, ny, nz = self.grid_size
        x = spconv.SparseConvTensor(
            voxel_features, voxel_coords.to(torch.int32).contiguous(), [nz, ny, nx], batch_size
        )
        x = self.stem(x)
        out: dict[int, Tensor] = {}
        for stride, stage in zip(self.strides, self.stages):
            x = stage(x)
            if stride in self.out_strides:
                dense = x.dense()  # [B, C, D, H, W]
                b, c, d, h, w = dense.shape
                out[stride] = dense.reshape(b, c * d, h, w)  # fold height into channels
        return out
