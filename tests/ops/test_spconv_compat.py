"""spconv runs forward and backward on CPU, and its numerics match dense torch conv3d."""

from __future__ import annotations

import pytest
import spconv.pytorch as spconv
import torch
import torch.nn.functional as F

import conquer.ops.spconv_compat  # noqa: F401  (applies the patch)


def _sparse_input(seed=0, shape=(6, 7, 8), channels=3, density=0.3):
    g = torch.Generator().manual_seed(seed)
    active = torch.rand(shape, generator=g) < density
    coords = active.nonzero().int()
    feats = torch.randn(len(coords), channels, generator=g, dtype=torch.float64)
    batch = torch.zeros(len(coords), 1, dtype=torch.int32)
    indices = torch.cat([batch, coords], dim=1)
    return feats, indices, shape


def _dense(feats, indices, shape):
    dense = torch.zeros(1, feats.shape[1], *shape, dtype=feats.dtype)
    z, y, x = indices[:, 1].long(), indices[:, 2].long(), indices[:, 3].long()
    dense[0, :, z, y, x] = feats.T
    return dense


@pytest.mark.parametrize("kind", ["subm", "strided"])
def test_sparse_conv_matches_dense_conv3d(kind):
    feats, indices, shape = _sparse_input()
    cin, cout = feats.shape[1], 4
    torch.manual_seed(0)
    if kind == "subm":
        conv = spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key="s")
        stride, padding = 1, 1
    else:
        conv = spconv.SparseConv3d(cin, cout, 3, stride=2, padding=1, bias=False)
        stride, padding = 2, 1
    conv = conv.double()
    feats_sp = feats.clone().requires_grad_(True)
    out = conv(spconv.SparseConvTensor(feats_sp, indices, list(shape), 1))
    # spconv stores weights as [out, k, k, k, in]; conv3d wants [out, in, k, k, k].
    weight = conv.weight.detach().permute(0, 4, 1, 2, 3).contiguous().requires_grad_(True)
    dense_in = _dense(feats, indices, shape).requires_grad_(True)
    ref = F.conv3d(dense_in, weight, stride=stride, padding=padding)
    idx = out.indices.long()
    ref_at = ref[0, :, idx[:, 1], idx[:, 2], idx[:, 3]].T
    if kind == "subm":  # submanifold: outputs only at input sites
        assert torch.equal(out.indices, indices)
    else:  # the regular conv's active outputs are exactly the non-zero-receptive-field sites
        mask = F.conv3d(_dense(torch.ones_like(feats[:, :1]), indices, shape),
                        torch.ones(1, 1, 3, 3, 3, dtype=feats.dtype), stride=2, padding=1)
        assert len(idx) == int((mask > 0).sum())
    torch.testing.assert_close(out.features, ref_at, atol=1e-10, rtol=1e-10)
    # Backward: same upstream gradient on the active outputs.
    upstream = torch.randn_like(out.features)
    out.features.backward(upstream)
    grad_dense = torch.zeros_like(ref)
    grad_dense[0, :, idx[:, 1], idx[:, 2], idx[:, 3]] = upstream.T
    ref.backward(grad_dense)
    z, y, x = indices[:, 1].long(), indices[:, 2].long(), indices[:, 3].long()
    torch.testing.assert_close(feats_sp.grad, dense_in.grad[0, :, z, y, x].T, atol=1e-10, rtol=1e-10)
    w_grad = conv.weight.grad.permute(0, 4, 1, 2, 3)
    if kind == "subm":
        # Submanifold convs only see active neighbours of active outputs, which equals the
        # dense conv restricted to active output sites.
        torch.testing.assert_close(w_grad, weight.grad, atol=1e-9, rtol=1e-9)
    else:
        torch.testing.assert_close(w_grad, weight.grad, atol=1e-9, rtol=1e-9)


def test_patch_reports_cpu():
    import spconv.pytorch.cppcore as cppcore

    from conquer.ops.spconv_compat import patch_spconv

    assert patch_spconv() == (not torch.cuda.is_available())
    if not torch.cuda.is_available():
        assert cppcore.get_current_stream() == 0


@pytest.mark.parametrize("threads", [1, 2])
def test_many_random_grids_with_threads(threads):
    """The unpatched CPU scatter-add gave ~1% wrong outputs with 2 torch threads."""
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        bad = 0
        for seed in range(10):
            feats, indices, shape = _sparse_input(seed, shape=(10, 12, 14))
            torch.manual_seed(seed)
            conv = spconv.SubMConv3d(3, 4, 3, padding=1, bias=False).double()
            out = conv(spconv.SparseConvTensor(feats, indices, list(shape), 1))
            weight = conv.weight.detach().permute(0, 4, 1, 2, 3).contiguous()
            ref = F.conv3d(_dense(feats, indices, shape), weight, padding=1)
            idx = out.indices.long()
            ref_at = ref[0, :, idx[:, 1], idx[:, 2], idx[:, 3]].T
            bad += int(((out.features - ref_at).abs() > 1e-9).any(1).sum())
        assert bad == 0
    finally:
        torch.set_num_threads(old)


def test_scatter_add_is_thread_safe():
    import spconv.pytorch.ops as ops
    from spconv.pytorch.cppcore import torch_tensor_to_tv

    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for _ in range(50):
            n, m = 500, 300
            buf = torch.randn(m + 20, 4, dtype=torch.float64)  # buffer longer than the indices, as spconv's
            idx = torch.randperm(n)[:m].int()
            out = torch.zeros(n, 4, dtype=torch.float64)
            ops.SpconvOps.scatter_add_cpu(torch_tensor_to_tv(out), torch_tensor_to_tv(buf), torch_tensor_to_tv(idx))
            ref = torch.zeros(n, 4, dtype=torch.float64).index_add_(0, idx.long(), buf[:m])
            assert torch.equal(out, ref)
    finally:
        torch.set_num_threads(old)
