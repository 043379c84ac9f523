"""Sparse ResNet backbone and BEV FPN: shapes, gradients, empty samples, numerics (CPU)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from conquer.config import VoxelConfig
from conquer.models.bev_fpn import BEVFPN
from conquer.models.sparse_resnet import SparseResNet3d

GRID = (128, 128, 16)  # (nx, ny, nz)
# The paper's channels and layout on a tiny grid (fast on CPU: ~2000 voxels).
TINY = dict(in_channels=5, stem_channels=(16, 16, 32), stage_channels=(64, 128, 256), blocks_per_stage=(2, 2, 2))


def _voxels(n: int = 2000, batch_size: int = 2, empty: tuple[int, ...] = (1,), seed: int = 0):
    """Random unique voxels [n, 4] (batch, z, y, x) of the non-empty samples, and features [n, 5]."""
    g = torch.Generator().manual_seed(seed)
    nx, ny, nz = GRID
    full = [b for b in range(batch_size) if b not in empty]
    per = n // len(full)
    coords = []
    for b in full:
        flat = torch.randperm(nz * ny * nx, generator=g)[:per]
        z, y, x = flat // (ny * nx), flat // nx % ny, flat % nx
        coords.append(torch.stack([torch.full_like(z, b), z, y, x], 1))
    coords = torch.cat(coords).int()
    feats = torch.randn(len(coords), 5, generator=g)
    return feats, coords


def _model(**kw) -> SparseResNet3d:
    torch.manual_seed(0)
    return SparseResNet3d(**{**TINY, "grid_size": GRID, **kw})


def test_shapes_and_empty_sample_is_zero():
    model = _model()
    assert model.strides == (4, 8, 16)  # the strided stem: no stage at full resolution
    # 17 sparse voxels tall (z_pad 1) -> 9 after the stem -> 5, 3, 2 per stage, then each
    # z-reducing conv halves the height before it is folded into channels.
    assert model.spatial_shapes == ((5, 32, 32), (3, 16, 16), (2, 8, 8))
    feats, coords = _voxels()
    maps = model(feats, coords, batch_size=2)
    assert list(maps) == [4, 8, 16]
    for (s, bev), c, d in zip(maps.items(), model.stage_channels, (3, 2, 1)):
        assert bev.shape == (2, c * d, 128 // s, 128 // s)
        assert model.out_channels[s] == c * d
        assert bev[0].abs().sum() > 0
        assert torch.count_nonzero(bev[1]) == 0  # sample 1 has no voxels
    fpn8 = BEVFPN([model.out_channels[s] for s in model.strides], model.strides, 256, out_stride=8)
    fpn4 = BEVFPN([model.out_channels[s] for s in model.strides], model.strides, 256, out_stride=4)
    assert fpn8(maps).shape == (2, 256, 16, 16)
    assert fpn4(maps).shape == (2, 256, 32, 32)
    assert fpn8.strides == (8, 16) and fpn4.strides == (4, 8, 16)


def test_out_strides_restricts_dense_maps():
    model = _model(out_strides=(8, 16))
    feats, coords = _voxels()
    maps = model(feats, coords, batch_size=2)
    assert list(maps) == [8, 16]
    assert sorted(int(k) for k in model.z_reduce) == [8, 16]  # no z-reducing conv for an unused map
    fpn = BEVFPN([model.out_channels[8], model.out_channels[16]], (8, 16), 64, out_stride=8)
    assert fpn(maps).shape == (2, 64, 16, 16)
    with pytest.raises(ValueError):
        _model(out_strides=(3,))


def test_strided_block_equals_two_separate_strided_convs():
    """The fused conv (main branch + shortcut filters) is the code's two strided convs."""
    import spconv.pytorch as spconv

    torch.manual_seed(0)
    block = SparseResNet3d(5, (16,), (8,), (1,), grid_size=GRID, z_reduce=False).double().eval()
    blk = block.stages[0][0]
    for bn in (blk.bn1, blk.bn2, blk.bn_short):
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
    feats, coords = _voxels(n=600, batch_size=1, empty=())
    nx, ny, nz = GRID
    x = block.stem(spconv.SparseConvTensor(feats.double(), coords, [nz + 1, ny, nx], 1))
    got = blk(x)
    w = blk.conv1.weight  # [2 * cout, k, k, k, cin]
    main = spconv.SparseConv3d(16, 8, 3, stride=2, padding=1, bias=False).double()
    short = spconv.SparseConv3d(16, 8, 3, stride=2, padding=1, bias=False).double()
    main.weight.data.copy_(w[:8])
    short.weight.data.copy_(w[8:])
    m = main(x)
    m = m.replace_feature(F.relu(blk.bn1(m.features)))
    m = blk.conv2(m)
    ref = F.relu(blk.bn2(m.features) + blk.bn_short(short(x).features))
    assert torch.equal(got.indices, m.indices)
    torch.testing.assert_close(got.features, ref, atol=1e-12, rtol=1e-12)


def test_all_empty_batch_gives_zeros():
    model = _model()
    maps = model(torch.zeros(0, 5), torch.zeros(0, 4, dtype=torch.int32), batch_size=3)
    for (s, bev), (d, h, w) in zip(maps.items(), model.spatial_shapes):
        assert bev.shape == (3, model.out_channels[s], h, w)
        assert torch.count_nonzero(bev) == 0


@pytest.mark.parametrize("out_stride", [8, 4])
def test_every_parameter_gets_a_gradient(out_stride):
    strides = [s for s in (4, 8, 16) if s >= out_stride]
    model = _model(out_strides=strides).train()
    fpn = BEVFPN([model.out_channels[s] for s in strides], strides, 32, out_stride=out_stride)
    feats, coords = _voxels(seed=1)
    out = fpn(model(feats.requires_grad_(True), coords, batch_size=2))
    (out**2).mean().backward()
    params = list(model.named_parameters()) + list(fpn.named_parameters())
    no_grad = [n for n, p in params if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not no_grad
    zero = [n for n, p in params if p.grad.abs().sum() == 0]
    assert not zero
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_first_subm_conv_matches_dense_conv3d():
    model = _model(stem_stride=1).double()
    conv = model.stem[0][0]
    feats, coords = _voxels(n=500, batch_size=1, empty=())
    feats = feats.double()
    import spconv.pytorch as spconv

    nx, ny, nz = GRID
    assert isinstance(conv, spconv.SubMConv3d)
    out = conv(spconv.SparseConvTensor(feats, coords, [nz, ny, nx], 1))
    assert torch.equal(out.indices, coords)  # submanifold: outputs at the input sites only
    dense = torch.zeros(1, 5, nz, ny, nx, dtype=torch.float64)
    z, y, x = coords[:, 1].long(), coords[:, 2].long(), coords[:, 3].long()
    dense[0, :, z, y, x] = feats.T
    # spconv stores weights as [out, k, k, k, in]; conv3d wants [out, in, k, k, k].
    ref = F.conv3d(dense, conv.weight.permute(0, 4, 1, 2, 3), padding=1)[0, :, z, y, x].T
    torch.testing.assert_close(out.features, ref, atol=1e-10, rtol=1e-10)


def test_paper_size_layout_and_parameter_count():
    """The released code's R18 layout at paper size: strides, heights, folded channels and
    parameters counted from its layer definitions (sparse_net.py, see benchmarks/model.py)."""
    grid = VoxelConfig().grid_size
    assert grid == (1504, 1504, 40)
    model = SparseResNet3d(5, (16, 16, 32), (64, 128, 256), (2, 2, 2), grid_size=grid)
    assert model.sparse_shape == (41, 1504, 1504)
    assert model.spatial_shapes == ((11, 376, 376), (6, 188, 188), (3, 94, 94))
    # EFG sparse_net.py:285: out_channels_multiplier [6, 3, 2] for res2, res3, res4.
    assert model.out_channels == {4: 6 * 64, 8: 3 * 128, 16: 2 * 256}
    n_backbone = sum(p.numel() for p in model.parameters())
    stem = 5 * 16 * 27 + 16 * 16 * 27 + 16 * 32 * 27 + 2 * (16 + 16 + 32)
    stages = sum(2 * ci * co * 27 + co * co * 27 + 3 * 2 * co + 2 * co * co * 27 + 4 * co
                 for ci, co in ((32, 64), (64, 128), (128, 256)))
    z_out = sum(c * c * 3 + 2 * c for c in (64, 128, 256))
    assert n_backbone == stem + stages + z_out == 9_576_176
    fpn = BEVFPN([model.out_channels[8], model.out_channels[16]], (8, 16), 256, out_stride=8)
    n_fpn = sum(p.numel() for p in fpn.parameters())
    # BN laterals for P3 and P4, one BN 3x3 output conv on P3; no conv biases.
    assert n_fpn == 384 * 256 + 512 * 256 + 2 * 256 + 256 * 256 * 9 + 2 * 256 + 2 * 256
