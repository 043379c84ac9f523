"""BoxAttention against a naive per-point reference, gradients, init and rotation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conquer.models.box_attention import BoxAttention


def _randomise(module: BoxAttention, seed: int) -> None:
    """Non-zero offsets and attention logits so that the test sees every term."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for lin in (module.sampling_offsets, module.linear_attn, module.value_proj, module.out_proj):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=gen, dtype=lin.weight.dtype) * 0.3)
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=gen, dtype=lin.bias.dtype) * 0.3)


def _bilinear(img: np.ndarray, x: float, y: float) -> np.ndarray:
    """``img`` [C, H, W] at normalised (x, y), align_corners=False, zeros outside."""
    _, hgt, wid = img.shape
    px, py = x * wid - 0.5, y * hgt - 0.5  # pixel centres at integer coordinates
    x0, y0 = math.floor(px), math.floor(py)
    fx, fy = px - x0, py - y0
    out = np.zeros(img.shape[0])
    for yy, wy in ((y0, 1.0 - fy), (y0 + 1, fy)):
        for xx, wx in ((x0, 1.0 - fx), (x0 + 1, fx)):
            if 0 <= yy < hgt and 0 <= xx < wid:
                out += wy * wx * img[:, yy, xx]
    return out


def _naive(module: BoxAttention, query: torch.Tensor, value: torch.Tensor, ref: torch.Tensor) -> np.ndarray:
    """One query, head and point at a time, from the formulas in the module docstring."""
    np_ = lambda t: t.detach().double().numpy()  # noqa: E731
    wo, bo = np_(module.sampling_offsets.weight), np_(module.sampling_offsets.bias)
    wa, ba = np_(module.linear_attn.weight), np_(module.linear_attn.bias)
    wv, bv = np_(module.value_proj.weight), np_(module.value_proj.bias)
    wout, bout = np_(module.out_proj.weight), np_(module.out_proj.bias)
    qry, val, boxes = np_(query), np_(value), np_(ref)
    nb, nq, c = qry.shape
    nh, n = module.num_heads, module.num_points
    ch, nvar = c // nh, module.num_box_params
    out = np.zeros((nb, nq, c))
    for b in range(nb):
        proj = np.einsum("oc,chw->ohw", wv, val[b]) + bv[:, None, None]  # value_proj per pixel
        for iq in range(nq):
            offs = wo @ qry[b, iq] + bo
            logits = wa @ qry[b, iq] + ba
            cx, cy, bw, bh = boxes[b, iq, :4]
            heads = []
            for hd in range(nh):
                o = offs[hd * nvar : (hd + 1) * nvar]
                ccx, ccy = cx + o[0] / 8 * bw, cy + o[1] / 8 * bh
                sw = bw * math.exp(min(max(o[2] / 8, -math.log(16)), math.log(16)))
                sh = bh * math.exp(min(max(o[3] / 8, -math.log(16)), math.log(16)))
                unit = 2 * math.pi / 16 if module.init == "code" else 1.0  # a 16th of a turn | a radian
                ang = boxes[b, iq, 4] + o[4] * unit if module.with_rotation else 0.0
                lg = logits[hd * n * n : (hd + 1) * n * n]
                wts = np.exp(lg - lg.max())
                wts /= wts.sum()
                acc = np.zeros(ch)
                for i in range(n):  # rows: along the box height
                    for j in range(n):  # columns: along the box width
                        u, v = ((j + 0.5) / n - 0.5) * sw, ((i + 0.5) / n - 0.5) * sh
                        x = ccx + u * math.cos(ang) - v * math.sin(ang)
                        y = ccy + u * math.sin(ang) + v * math.cos(ang)
                        acc += wts[i * n + j] * _bilinear(proj[hd * ch : (hd + 1) * ch], x, y)
                heads.append(acc)
            out[b, iq] = wout @ np.concatenate(heads) + bout
    return out


def _inputs(rotation: bool, seed: int, b: int = 2, q: int = 4, c: int = 8, h: int = 5, w: int = 7):
    gen = torch.Generator().manual_seed(seed)
    query = torch.randn(b, q, c, generator=gen, dtype=torch.float64)
    value = torch.randn(b, c, h, w, generator=gen, dtype=torch.float64)
    # Centres spill over the map edge so that zero padding is exercised.
    centre = torch.rand(b, q, 2, generator=gen, dtype=torch.float64) * 1.2 - 0.1
    size = torch.rand(b, q, 2, generator=gen, dtype=torch.float64) * 0.6 + 0.1
    parts = [centre, size]
    if rotation:
        parts.append((torch.rand(b, q, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi)
    return query, value, torch.cat(parts, -1)


@pytest.mark.parametrize("init", ["code", "zero"])
@pytest.mark.parametrize("rotation", [False, True])
@pytest.mark.parametrize("num_points", [3, 5])
def test_matches_naive_reference(rotation, num_points, init):
    torch.manual_seed(0)
    module = BoxAttention(d_model=8, num_heads=2, num_points=num_points, with_rotation=rotation, init=init).double()
    _randomise(module, seed=1)
    query, value, ref = _inputs(rotation, seed=2)
    got = module(query, value, ref).detach().numpy()
    np.testing.assert_allclose(got, _naive(module, query, value, ref), atol=1e-5, rtol=0)


def test_key_padding_mask_zeroes_cells():
    module = BoxAttention(d_model=8, num_heads=2, num_points=3, with_rotation=False).double()
    _randomise(module, seed=3)
    query, value, ref = _inputs(False, seed=4)
    mask = torch.zeros(value.shape[0], value.shape[2], value.shape[3], dtype=torch.bool)
    mask[:, :, 3:] = True
    # Padding reads as zero *after* value_proj (so not even its bias survives there).
    zeroed = module(query, value, ref, key_padding_mask=mask)
    with torch.no_grad():
        proj = module.value_proj(value.permute(0, 2, 3, 1)).masked_fill(mask[..., None], 0.0)
        # A value whose projection equals the masked projection: invert the affine map.
        inv = torch.linalg.solve(module.value_proj.weight, (proj - module.value_proj.bias).reshape(-1, 8).T).T
        value2 = inv.reshape(proj.shape).permute(0, 3, 1, 2)
    np.testing.assert_allclose(zeroed.detach().numpy(), module(query, value2, ref).detach().numpy(), atol=1e-10)


@pytest.mark.parametrize("rotation", [False, True])
def test_gradients_reach_everything(rotation):
    module = BoxAttention(d_model=8, num_heads=2, num_points=3, with_rotation=rotation).double()
    _randomise(module, seed=5)
    query, value, ref = _inputs(rotation, seed=6)
    query.requires_grad_(True)
    value.requires_grad_(True)
    ref.requires_grad_(True)
    module(query, value, ref).square().sum().backward()
    for name, tensor in [("query", query), ("value", value), ("ref_boxes", ref), *module.named_parameters()]:
        assert tensor.grad is not None, name
        assert torch.isfinite(tensor.grad).all(), name
        assert tensor.grad.abs().sum() > 0, name


def test_init_and_offset_parameter_names():
    module = BoxAttention(d_model=16, num_heads=4, num_points=5, with_rotation=True, init="zero")
    offset_names = [n for n, _ in module.named_parameters() if BoxAttention.offset_lr_key in n]
    assert offset_names == ["sampling_offsets.weight", "sampling_offsets.bias"]
    assert module.sampling_offsets.out_features == 4 * 5
    assert module.linear_attn.out_features == 4 * 25
    for lin in (module.sampling_offsets, module.linear_attn):
        assert not lin.weight.any() and not lin.bias.any()
    layers = ("sampling_offsets", "linear_attn", "value_proj", "out_proj")
    assert set(module.state_dict()) == {f"{m}.{p}" for m in layers for p in ("weight", "bias")}
    query = torch.randn(1, 3, 16)
    ref = torch.tensor([[[0.3, 0.6, 0.2, 0.1, 0.4], [0.5, 0.5, 0.3, 0.3, -1.0], [0.9, 0.1, 0.05, 0.2, 2.0]]])
    boxes = module.sampling_boxes(query, ref)
    torch.testing.assert_close(boxes, ref[:, :, None].expand(-1, -1, 4, -1))


def test_code_init_starts_each_head_on_its_own_window():
    """The released code's init (box_attention.py:52-60, 80): zero offset weights, a U(0, 1)
    bias, so every head starts from the reference box shifted by bias / 8 of its size,
    enlarged by bias / 8 (additively there, by exp here: equal to first order) and, in the
    decoder, turned by bias / 16 of a turn; the attention logits stay zero."""
    torch.manual_seed(3)
    module = BoxAttention(d_model=16, num_heads=4, num_points=5, with_rotation=True).double()
    assert module.init == "code"
    bias = module.sampling_offsets.bias.detach().view(4, 5)
    assert not module.sampling_offsets.weight.any() and not module.linear_attn.weight.any()
    assert ((bias >= 0) & (bias < 1)).all() and bias.std() > 0.1
    ref = torch.tensor([[[0.3, 0.6, 0.2, 0.1, 0.4]]], dtype=torch.float64)
    boxes = module.sampling_boxes(torch.randn(1, 1, 16, dtype=torch.float64), ref)[0, 0]  # [heads, 5]
    torch.testing.assert_close(boxes[:, :2], ref[0, 0, :2] + bias[:, :2] / 8 * ref[0, 0, 2:4])
    torch.testing.assert_close(boxes[:, 2:4], ref[0, 0, 2:4] * torch.exp(bias[:, 2:4] / 8))
    torch.testing.assert_close(boxes[:, 4], ref[0, 0, 4] + bias[:, 4] / 16 * 2 * math.pi)
    encoder = BoxAttention(d_model=16, num_heads=4, num_points=5, with_rotation=False)
    assert encoder.sampling_offsets.bias.min() >= 0 and encoder.sampling_offsets.bias.any()


@pytest.mark.parametrize("rotation", [False, True])
def test_constant_map_at_init(rotation):
    """Zero offsets, uniform weights, points inside the map: out_proj(value_proj(const))."""
    torch.manual_seed(0)
    c = 16
    module = BoxAttention(d_model=c, num_heads=4, num_points=5, with_rotation=rotation, init="zero").double()
    const = torch.randn(c, dtype=torch.float64)
    h, w = 20, 30
    value = const[None, :, None, None].expand(2, c, h, w)
    query = torch.randn(2, 6, c, dtype=torch.float64)
    # Every point at least one pixel inside the map (rotated corners reach 0.5 * sqrt(2) * size).
    centre = torch.rand(2, 6, 2, dtype=torch.float64) * 0.3 + 0.35
    size = torch.rand(2, 6, 2, dtype=torch.float64) * 0.2 + 0.05
    parts = [centre, size] + ([torch.rand(2, 6, 1, dtype=torch.float64) * 6.0] if rotation else [])
    out = module(query, value, torch.cat(parts, -1))
    expected = module.out_proj(module.value_proj(const))
    torch.testing.assert_close(out, expected.expand_as(out), atol=1e-10, rtol=0)


def test_rotation_by_90_degrees_samples_transposed_positions():
    """A box turned by 90 degrees on map V reads what the unturned box reads on V turned.

    Turning the map about its centre (x, y) -> (1 - y, x) is, on a square pixel grid, the
    exact index permutation ``V'[r, c] = V[c, W - 1 - r]``, so bilinear sampling agrees
    point for point, for any attention weights (offsets stay zero: the centre offsets are
    in the map frame and would not turn with the box).
    """
    torch.manual_seed(0)
    c, n = 8, 5
    module = BoxAttention(d_model=c, num_heads=2, num_points=n, with_rotation=True, init="zero").double()
    with torch.no_grad():
        module.linear_attn.weight.normal_(0.0, 0.5)
        module.linear_attn.bias.normal_(0.0, 0.5)
    value = torch.randn(1, c, 9, 9, dtype=torch.float64)
    turned = value.flip(-1).transpose(-1, -2)
    query = torch.randn(1, 3, c, dtype=torch.float64)
    wh = torch.tensor([[[0.5, 0.2], [0.3, 0.7], [0.37, 0.37]]], dtype=torch.float64)
    centre = torch.full((1, 3, 2), 0.5, dtype=torch.float64)
    quarter = torch.full((1, 3, 1), math.pi / 2, dtype=torch.float64)
    out_turned_box = module(query, value, torch.cat([centre, wh, quarter], -1))
    out_turned_map = module(query, turned, torch.cat([centre, wh, torch.zeros_like(quarter)], -1))
    torch.testing.assert_close(out_turned_box, out_turned_map, atol=1e-10, rtol=0)

    # The points themselves, offsets zero: turning by 90 degrees maps each point's box
    # coordinates (u, v) -> (-v, u); for a square box that is the unturned grid with its
    # indices transposed (and one axis reversed): point (i, j) -> point (j, n-1-i).
    for wh_box in ([0.3, 0.2], [0.25, 0.25]):
        ref = torch.tensor([[[0.4, 0.55, *wh_box, math.pi / 2]]], dtype=torch.float64)
        flat_ref = ref.clone()
        flat_ref[..., 4] = 0.0
        rel = module.sampling_locations(query[:, :1], ref)[0, 0, 0].view(n, n, 2) - ref[0, 0, :2]
        rel_flat = module.sampling_locations(query[:, :1], flat_ref)[0, 0, 0].view(n, n, 2) - ref[0, 0, :2]
        torch.testing.assert_close(rel[..., 0], -rel_flat[..., 1], atol=1e-12, rtol=0)
        torch.testing.assert_close(rel[..., 1], rel_flat[..., 0], atol=1e-12, rtol=0)
        if wh_box[0] == wh_box[1]:
            torch.testing.assert_close(rel, rel_flat.flip(1).transpose(0, 1), atol=1e-12, rtol=0)


def test_encoder_shapes_and_bad_inputs():
    """Encoder use: one query per BEV cell, window centred on the cell."""
    b, c, h, w = 2, 16, 6, 10
    module = BoxAttention(d_model=c, num_heads=4, num_points=5, with_rotation=False)
    value = torch.randn(b, c, h, w)
    ys, xs = torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w, indexing="ij")
    ref = torch.stack([xs, ys, torch.full_like(xs, 5 / w), torch.full_like(ys, 5 / h)], -1).view(1, h * w, 4)
    query = value.flatten(2).transpose(1, 2)
    out = module(query, value, ref.expand(b, -1, -1))
    assert out.shape == (b, h * w, c)
    with pytest.raises(ValueError, match="ref_boxes"):
        module(query, value, torch.zeros(b, h * w, 5))
    with pytest.raises(ValueError, match="divisible"):
        BoxAttention(d_model=10, num_heads=4)
