"""Sparse ResNet backbone and BEV FPN: shapes, gradients, empty samples, numerics (CPU)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from conquer.config import VoxelConfig
from conquer.models.bev_fpn import BEVFPN
from conquer.models.sparse_resnet import SparseResNet3d

GRID = (64, 64, 16)  # (nx, ny, nz)
# The paper's channels and layout on a tiny grid (fast on CPU: ~2000 voxels).
TINY = dict(in_channels=5, stem_channels=(16, 32), stage_channels=(32, 64, 128, 256), blocks_per_stage=(2, 2, 2, 2))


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
    feats, coords = _voxels()
    maps = model(feats, coords, batch_size=2)
    assert list(maps) == [1, 2, 4, 8]
    for (s, bev), (d, _, _), c in zip(maps.items(), model.spatial_shapes, model.stage_channels):
        assert bev.shape == (2, c * d, 64 // s, 64 // s)
        assert model.out_channels[s] == c * d
        assert bev[0].abs().sum() > 0
        assert torch.count_nonzero(bev[1]) == 0  # sample 1 has no voxels
    fpn8 = BEVFPN([model.out_channels[s] for s in model.strides], model.strides, 256, out_stride=8)
    fpn4 = BEVFPN([model.out_channels[s] for s in model.strides], model.strides, 256, out_stride=4)
    assert fpn8(maps).shape == (2, 256, 8, 8)
    assert fpn4(maps).shape == (2, 256, 16, 16)
    assert fpn8.strides == (8,) and fpn4.strides == (4, 8)


def test_out_strides_restricts_dense_maps():
    model = _model(out_strides=(4, 8))
    feats, coords = _voxels()
    maps = model(feats, coords, batch_size=2)
    assert list(maps) == [4, 8]
    fpn = BEVFPN([model.out_channels[4], model.out_channels[8]], (4, 8), 64, out_stride=4)
    assert fpn(maps).shape == (2, 64, 16, 16)
    with pytest.raises(ValueError):
        _model(out_strides=(3,))


def test_all_empty_batch_gives_zeros():
    model = _model()
    maps = model(torch.zeros(0, 5), torch.zeros(0, 4, dtype=torch.int32), batch_size=3)
    for (s, bev), (d, h, w) in zip(maps.items(), model.spatial_shapes):
        assert bev.shape == (3, model.out_channels[s], h, w)
        assert torch.count_nonzero(bev) == 0


@pytest.mark.parametrize("out_stride", [8, 4])
def test_every_parameter_gets_a_gradient(out_stride):
    model = _model().train()
    fpn = BEVFPN([model.out_channels[s] for s in model.strides], model.strides, 32, out_stride=out_stride)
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
    model = _model().double()
    conv = model.stem[0][0]
    feats, coords = _voxels(n=500, batch_size=1, empty=())
    feats = feats.double()
    import spconv.pytorch as spconv

    nx, ny, nz = GRID
    out = conv(spconv.SparseConvTensor(feats, coords, [nz, ny, nx], 1))
    assert torch.equal(out.indices, coords)  # submanifold: outputs at the input sites only
    dense = torch.zeros(1, 5, nz, ny, nx, dtype=torch.float64)
    z, y, x = coords[:, 1].long(), coords[:, 2].long(), coords[:, 3].long()
    dense[0, :, z, y, x] = feats.T
    # spconv stores weights as [out, k, k, k, in]; conv3d wants [out, in, k, k, k].
    ref = F.conv3d(dense, conv.weight.permute(0, 4, 1, 2, 3), padding=1)[0, :, z, y, x].T
    torch.testing.assert_close(out.features, ref, atol=1e-10, rtol=1e-10)


def test_paper_size_parameter_count():
    grid = VoxelConfig().grid_size
    assert grid == (1504, 1504, 40)
    model = SparseResNet3d(5, (16, 32), (32, 64, 128, 256), (2, 2, 2, 2), grid_size=grid)
    n_backbone = sum(p.numel() for p in model.parameters())
    # 27-tap 3D kernels make a sparse ResNet-18 ~27/9 x its 2D twin's convs: ~10.6 M.
    print(f"backbone parameters (paper size): {n_backbone}")
    assert n_backbone == 10_582_352
    assert model.spatial_shapes == ((40, 1504, 1504), (20, 752, 752), (10, 376, 376), (5, 188, 188))
    assert model.out_channels == {1: 1280, 2: 1280, 4: 1280, 8: 1280}
    fpn = BEVFPN([model.out_channels[8]], (8,), 256, out_stride=8)
    n_fpn = sum(p.numel() for p in fpn.parameters())
    print(f"FPN parameters (out_stride 8): {n_fpn}")
    assert n_fpn == 1280 * 256 + 256 + 256 * 256 * 9 + 256
