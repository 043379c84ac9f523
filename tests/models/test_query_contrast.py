"""ConQueR on top of Voxel-DETR: GT groups leave the queries alone, gradients reach h, g and
the online decoder but not the EMA copy, the noise stays in its bounds, every switch
changes the computation."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from conquer.config import ContrastConfig, load_config
from conquer.data.dataset import collate
from conquer.losses.contrast import QueryContrastCriterion, contrast_loss
from conquer.models.query_contrast import group_attention_mask, make_groups, noise_boxes
from conquer.models.voxel_detr import VoxelDETR
from conquer.ops.box_coder import BoxCoder
from tests.models.test_voxel_detr import _sample

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def qc_cfg():
    return load_config(REPO / "configs" / "conquer_tiny.toml")


def _with(cfg, **contrast):
    return dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, contrast=dataclasses.replace(cfg.model.contrast, **contrast)))


def _batch(cfg, model):
    return collate([_sample(cfg, n_gt=5, seed=1), _sample(cfg, n_gt=3, seed=2)], model.coder)


def _loss(cfg, model, batch, seed=0):
    torch.manual_seed(seed)  # the same noised groups for every variant
    crit = QueryContrastCriterion(model.num_classes, cfg.model.loss, model.coder, cfg.model.contrast)
    out = model(batch)
    return crit(out, batch["targets"], sum(len(t["labels"]) for t in batch["targets"])), out


def test_config_is_voxel_detr_plus_contrast(qc_cfg):
    base = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    assert qc_cfg.model.contrast.enabled and not base.model.contrast.enabled
    assert dataclasses.replace(qc_cfg, name=base.name, model=dataclasses.replace(
        qc_cfg.model, contrast=base.model.contrast)) == base


def test_groups_do_not_change_the_query_outputs(qc_cfg):
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg).train()
    batch = _batch(qc_cfg, model)
    with torch.no_grad():
        with_groups = model(batch)
        without = model({**batch, "targets": None})
    assert "groups" in with_groups and "groups" not in without
    assert with_groups["groups"]["online"][0]["logits"].shape[1] == 2 * 3 * 5  # T = 3 groups + negatives, 5 slots
    for a, b in zip(with_groups["heads"], without["heads"]):
        for key in ("logits", "codes", "embed"):
            assert (a[key] - b[key]).abs().max() <= 1e-5
    # Inference is Voxel-DETR's: no groups in eval mode.
    model.eval()
    with torch.no_grad():
        assert "groups" not in model(batch)


def test_gradients_reach_h_g_and_the_online_decoder_not_the_ema(qc_cfg):
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg)
    batch = _batch(qc_cfg, model)
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    (loss, _, _), _ = _loss(qc_cfg, model, batch)
    loss.backward()  # one step first: the zero-initialised box layers block gradients at init only
    opt.step()
    opt.zero_grad()
    (loss, parts, _), _ = _loss(qc_cfg, model, batch)
    assert {"qc0", "qc1", "qc2", "dn2/cls", "dn2/giou"} <= set(parts)
    loss.backward()
    named = dict(model.named_parameters())
    for prefix in ("contrast.h.", "contrast.g.", "decoder_layers.", "heads.", "query_pos."):
        params = [p for n, p in named.items() if n.startswith(prefix)]
        assert params and all(p.grad is not None and p.grad.abs().sum() > 0 for p in params), prefix
    ema = [p for n, p in named.items() if n.startswith("contrast.ema.")]
    assert ema and all(p.grad is None and not p.requires_grad for p in ema)
    # The optimiser never sees the EMA copy.
    from conquer.train.optim import parameter_groups

    ids = {id(p) for g in parameter_groups(model, qc_cfg.train.optim) for p in g["params"]}
    assert not ids & {id(p) for p in ema}


def test_ema_update_rule(qc_cfg):
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg)
    with torch.no_grad():
        for p in model.decoder_layers.parameters():
            p.add_(torch.randn_like(p))
    ema_before = [p.clone() for p in model.contrast.ema.decoder_layers.parameters()]
    model.contrast.ema.update(model, 0.9)
    for e0, e, o in zip(ema_before, model.contrast.ema.decoder_layers.parameters(), model.decoder_layers.parameters()):
        assert torch.allclose(e, 0.9 * e0 + 0.1 * o, atol=1e-6)
    model.contrast.ema.update(model, 0.0)  # momentum 0: the online decoder itself
    assert all(torch.equal(e, o) for e, o in zip(model.contrast.ema.parameters(),
               [p for m in (model.decoder_layers, model.query_pos, model.heads) for p in m.parameters()]))


def _local(shift_xy, heading):
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([shift_xy[..., 0] * c + shift_xy[..., 1] * s, -shift_xy[..., 0] * s + shift_xy[..., 1] * c], -1)


@pytest.mark.parametrize("mode", ["dn_detr", "corners"])
def test_box_noise_stays_in_its_bounds(mode):
    g = torch.Generator().manual_seed(0)
    boxes = torch.tensor([[10.0, -5.0, 1.0, 4.5, 2.0, 1.6, 0.7], [0.0, 3.0, 0.9, 0.8, 0.7, 1.8, -2.5]],
                         dtype=torch.float64)
    boxes = boxes.repeat(500, 1)
    cfg = ContrastConfig(box_noise=mode, box_noise_scale=0.4, heading_noise_turns=0.04)
    noised = noise_boxes(boxes, cfg, g)
    size = boxes[:, 3:6]
    local = _local(noised[:, :2] - boxes[:, :2], boxes[:, 6])
    shift = torch.cat([local, noised[:, 2:3] - boxes[:, 2:3]], 1)
    dh = noised[:, 6] - boxes[:, 6]
    assert dh.abs().max() <= 0.04 * 2 * math.pi + 1e-9 and dh.abs().max() > 0.2
    if mode == "dn_detr":
        assert (shift.abs() <= 0.2 * size + 1e-9).all()
        ratio = noised[:, 3:6] / size
        assert ratio.min() >= 0.6 - 1e-9 and ratio.max() <= 1.4 + 1e-9 and ratio.max() > 1.3
    else:  # each face moved by at most 0.4 * size / 2
        lo = shift - noised[:, 3:6] / 2 + size / 2
        hi = shift + noised[:, 3:6] / 2 - size / 2
        assert (lo.abs() <= 0.2 * size + 1e-9).all() and (hi.abs() <= 0.2 * size + 1e-9).all()
        assert lo.abs().max() > 0.15 * size.min()


def test_groups_labels_and_padding():
    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    targets = [{"labels": torch.tensor([0, 1, 2] * 100), "boxes": torch.tensor([[1.0, 2.0, 0.5, 2, 1, 1, 0.3]] * 300)},
               {"labels": torch.tensor([1]), "boxes": torch.tensor([[3.0, 2.0, 0.5, 2, 1, 1, 0.3]])}]
    torch.manual_seed(0)
    groups = make_groups(targets, ContrastConfig(groups=3, label_flip_prob=0.5), coder, 3, torch.float32)
    # T positives, then their T negative twins (each in its positive's attention block).
    assert groups.codes.shape == (2, 6, 300, 8) and groups.noised == [True] * 6
    assert groups.negative == [False] * 3 + [True] * 3 and groups.block == [0, 1, 2, 0, 1, 2]
    assert groups.valid[1].sum() == 1 and groups.valid[0].all()
    noisy = groups.cls_part[0].argmax(-1)  # [6, 300]: negatives get label noise too
    changed = (noisy != targets[0]["labels"]).float().mean().item()
    assert abs(changed - 0.5 * 2 / 3) < 0.05  # a flip draws any of the 3 classes
    with_original = make_groups(targets, ContrastConfig(include_original_gts=True), coder, 3, torch.float64)
    assert with_original.noised == [True] * 6 + [False] and with_original.block == [0, 1, 2, 0, 1, 2, 3]
    assert torch.allclose(with_original.codes[:, 6], with_original.target_codes)
    positives_only = make_groups(targets, ContrastConfig(dn_negatives=False), coder, 3, torch.float32)
    assert positives_only.noised == [True] * 3 and positives_only.negative == [False] * 3
    # Without denoising nothing trains the negatives: none are made.
    assert make_groups(targets, ContrastConfig(denoising=False), coder, 3, torch.float32).negative == [False] * 3
    assert make_groups([{"labels": torch.zeros(0, dtype=torch.long), "boxes": torch.zeros(0, 7)}],
                       ContrastConfig(), coder, 3, torch.float32) is None


def test_attention_mask():
    mask = group_attention_mask(4, 2, 3, torch.device("cpu"))
    assert mask.shape == (10, 10)
    assert not mask[:4, :4].any() and mask[:4, 4:].all() and mask[4:, :4].all()
    assert not mask[4:7, 4:7].any() and mask[4:7, 7:].all() and not mask[7:, 7:].any()


def test_positives_from_each_layer_or_the_last(qc_cfg):
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg)
    batch = _batch(qc_cfg, model)
    for positives in ("each_layer", "last_layer"):
        cfg = _with(qc_cfg, positives=positives)
        (_, parts, indices), out = _loss(cfg, model, batch)
        g = out["groups"]
        for layer in range(3):
            match = indices[f"dec{layer}" if positives == "each_layer" else "dec2"]
            b, _, e = g["gt_embed"][layer].shape
            want = contrast_loss(g["query_embed"][layer], g["gt_embed"][layer].reshape(b, 3, -1, e), g["info"].valid,
                                 match, cfg.model.contrast, 8.0)
            assert abs(parts[f"qc{layer}"].item() - want.item()) < 1e-6


@pytest.mark.parametrize("change", [
    {"projection": "none"}, {"projection": "both"}, {"contrast_layer": "last_decoder"},
    {"contrast_layer": "second_last_ffn"}, {"groups": 1}, {"include_original_gts": True},
    {"multi_positive": False}, {"similarity": "giou"}, {"box_noise": "corners"}, {"label_flip_prob": 0.0},
    {"embed_input": "delta"}, {"dn_negatives": False}, {"dn_weights": "detection"},
])
def test_each_model_switch_changes_the_computation(qc_cfg, change):
    def run(cfg):
        torch.manual_seed(0)
        model = VoxelDETR(cfg)
        (loss, parts, _), out = _loss(cfg, model, _batch(cfg, model))
        return float(loss), parts, out
    base_loss, _, _ = run(qc_cfg)
    loss, parts, out = run(_with(qc_cfg, **change))
    assert abs(loss - base_loss) > 1e-6
    if "multi_positive" in change:
        assert out["groups"]["contrast_groups"] == [6]  # the original GTs only (after 3 positives, 3 negatives)
    if "projection" in change:
        model = VoxelDETR(_with(qc_cfg, **change))
        assert (model.contrast.g is None) == (change["projection"] == "none")


@pytest.mark.parametrize("component,prefix", [("contrast", "qc"), ("denoising", "dn")])
def test_components_switch_off(qc_cfg, component, prefix):
    torch.manual_seed(0)
    cfg = _with(qc_cfg, **{component: False})
    model = VoxelDETR(cfg)
    (_, parts, _), out = _loss(cfg, model, _batch(cfg, model))
    assert not any(k.startswith(prefix) for k in parts)
    other = "dn" if prefix == "qc" else "qc"
    assert any(k.startswith(other) for k in parts)


def test_embedding_mlps_exist_only_when_used_and_stay_in_the_graph_without_gts(qc_cfg):
    assert VoxelDETR(_with(qc_cfg, similarity="giou")).contrast.h is None
    assert VoxelDETR(_with(qc_cfg, contrast=False)).contrast.h is None
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg)
    sample = _sample(qc_cfg, n_gt=0, seed=3)
    batch = collate([sample, sample], model.coder)
    (loss, parts, _), out = _loss(qc_cfg, model, batch)
    assert "groups" not in out and not any(k.startswith(("qc", "dn")) for k in parts)
    loss.backward()
    # DDP needs the same parameters in every rank's graph: h and g take part with a zero gradient.
    for p in list(model.contrast.h.parameters()) + list(model.contrast.g.parameters()):
        assert p.grad is not None and p.grad.abs().sum() == 0


def test_direction_loss_on_the_queries_not_on_the_noised_copies(qc_cfg):
    # A noised copy keeps its GT's heading, so its direction target would always be "do not
    # turn": the denoising loss leaves the direction head out. (The tiny configs' "points"
    # head reads the last layer's boxes and the GT boxes.)
    assert qc_cfg.model.loss.heading_regression == "axis" and qc_cfg.model.direction.head == "points"
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg)
    (_, parts, _), _ = _loss(qc_cfg, model, _batch(qc_cfg, model))
    assert {"dec2/direction", "gt/direction"} <= set(parts) and "dec0/direction" not in parts
    assert any(k.startswith("dn") for k in parts)
    assert not any(k.startswith("dn") and k.endswith("/direction") for k in parts)


def _codes(shape, generator):
    """Valid random box codes [..., 8]: centre / size in (0, 1), a unit (sin, cos)."""
    angle = torch.rand(shape, generator=generator) * 2 * math.pi
    return torch.cat([torch.rand(*shape, 6, generator=generator) * 0.8 + 0.1, angle.sin()[..., None],
                      angle.cos()[..., None]], dim=-1)


def test_contrast_embedding_is_the_predicted_box_not_the_deltas(qc_cfg):
    # The released code embeds cat(class logits, refined box): the same deltas on two
    # reference boxes are two different predictions, so two different embeddings.
    from conquer.models.voxel_detr import PredictionHead

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    head = PredictionHead(16, 3)
    torch.nn.init.normal_(head.box.layers[-1].weight, std=0.1)
    hidden = torch.randn(2, 5, 16, generator=g)
    a, b = head(hidden, _codes((2, 5), g)), head(hidden, _codes((2, 5), g))
    assert (a["embed"] - b["embed"]).abs().max() > 0.05
    assert torch.equal(a["embed"], torch.cat([a["logits"], a["codes"]], -1))
    assert torch.equal(a["delta"], b["delta"]) and torch.equal(a["logits"], b["logits"])
    # Both sides of the contrast use it: queries and GT copies embed logits + codes.
    model = VoxelDETR(qc_cfg)
    (_, _, _), out = _loss(qc_cfg, model, _batch(qc_cfg, model))
    grp = out["groups"]
    for layer, h in enumerate(out["heads"]):
        want = model.contrast.embed_queries(torch.cat([h["logits"], h["codes"]], -1))
        assert torch.allclose(grp["query_embed"][layer], want, atol=1e-6)
    # The ablation's input: logits + the raw box MLP output, blind to the reference box.
    delta_qc = VoxelDETR(_with(qc_cfg, embed_input="delta")).contrast
    assert torch.equal(delta_qc.features(a), delta_qc.features(b))
    assert torch.equal(delta_qc.features(a), torch.cat([a["logits"], a["delta"]], -1))


def _group_forward(model, cfg, batch, groups=None, ref_shift=0.0):
    """The contrast module on one batch: (query outputs, group outputs, groups)."""
    memory, enc = model.proposals(model.bev(batch))
    _, ref, cls_part = model.queries(memory, enc)
    if groups is None:
        torch.manual_seed(0)
        groups = make_groups(batch["targets"], cfg.model.contrast, model.coder, model.num_classes, memory.dtype)
    ref = torch.cat([(ref[..., :6] + ref_shift).clamp(0.01, 0.99), ref[..., 6:]], -1)
    heads, out = model.contrast(model, memory, ref, cls_part, groups)
    return heads, out, groups, memory


def test_gt_side_is_the_online_head_without_gradient_on_the_ema_hidden_states(qc_cfg):
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg).eval()  # eval: BN statistics fixed, so the recomputation below matches
    with torch.no_grad():  # online heads away from their EMA copy (an EMA lags behind)
        for p in model.heads.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    batch = _batch(qc_cfg, model)
    _, out, groups, memory = _group_forward(model, qc_cfg, batch)
    cg = out["contrast_groups"]
    codes, cls = groups.select(cg)
    mask = group_attention_mask(0, len(cg), groups.num_slots, codes.device)
    with torch.no_grad():
        ema = model.decode(memory, codes, cls, stack=model.contrast.ema, mask=mask)
    refs = [codes] + [e["codes"] for e in ema[:-1]]  # each EMA layer's input box
    for layer, (e, r) in enumerate(zip(ema, refs)):
        online = model.heads[layer](e["hidden"], r)
        want = model.contrast.embed_gts(torch.cat([online["logits"], online["codes"]], -1))
        assert torch.allclose(out["gt_embed"][layer], want, atol=1e-5)
        ema_head = model.contrast.embed_gts(torch.cat([e["logits"], e["codes"]], -1))
        assert (out["gt_embed"][layer] - ema_head).abs().max() > 1e-4  # the two heads differ here
        assert torch.allclose(out["ema_codes"][layer], online["codes"])
    # No gradient from the GT side into the head (h still learns from both sides).
    gt_side = sum(e.sum() for e in out["gt_embed"])
    grads = torch.autograd.grad(gt_side, list(model.heads.parameters()) + list(model.contrast.h.parameters()),
                                allow_unused=True)
    n_head = len(list(model.heads.parameters()))
    assert all(gr is None for gr in grads[:n_head]) and all(gr is not None for gr in grads[n_head:])
    # The switch: the EMA copy of the heads (as before).
    cfg = _with(qc_cfg, gt_head="ema")
    model.contrast.cfg = cfg.model.contrast
    _, out, _, _ = _group_forward(model, cfg, batch, groups)
    for layer, e in enumerate(ema):
        want = model.contrast.embed_gts(torch.cat([e["logits"], e["codes"]], -1))
        assert torch.allclose(out["gt_embed"][layer], want, atol=1e-5)


@pytest.mark.parametrize("mode", ["dn_detr", "corners"])
def test_denoising_negatives_are_noised_beyond_the_positives(mode):
    coder = BoxCoder((-40.0, -40.0, -2.0, 40.0, 40.0, 4.0))
    boxes = torch.tensor([[10.0, -5.0, 1.0, 4.5, 2.0, 1.6, 0.7], [0.0, 3.0, 0.9, 0.8, 0.7, 1.8, -2.5]],
                         dtype=torch.float64).repeat(200, 1)
    torch.manual_seed(0)
    cfg = ContrastConfig(box_noise=mode, box_noise_scale=0.4, heading_noise_turns=0.04)
    groups = make_groups([{"labels": torch.zeros(len(boxes), dtype=torch.long), "boxes": boxes}], cfg, coder, 3,
                         torch.float64)
    assert groups.codes.shape[1] == 6 and groups.negative == [False] * 3 + [True] * 3
    noised = coder.decode(groups.codes[0])  # [6, N, 7]
    size = boxes[:, 3:6]
    local = _local(noised[..., :2] - boxes[:, :2], boxes[:, 6])
    shift = torch.cat([local, noised[..., 2:3] - boxes[:, 2:3]], -1)
    dh = torch.remainder(noised[..., 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    turn = 0.04 * 2 * math.pi
    pos, neg = slice(0, 3), slice(3, 6)
    assert dh[pos].abs().max() <= turn + 1e-9
    assert dh[neg].abs().min() >= turn - 1e-9 and dh[neg].abs().max() <= 2 * turn + 1e-9
    if mode == "dn_detr":  # centre shift in [0.2, 0.4) x size per axis, size ratio 1 +/- [0.4, 0.8)
        assert (shift[pos].abs() <= 0.2 * size + 1e-9).all()
        assert (shift[neg].abs() >= 0.2 * size - 1e-9).all() and (shift[neg].abs() <= 0.4 * size + 1e-9).all()
        r = (noised[..., 3:6] / size - 1).abs()
        assert r[pos].max() <= 0.4 + 1e-9 and r[neg].min() >= 0.4 - 1e-9 and r[neg].max() <= 0.8 + 1e-9
    else:  # each face moved by [0.2, 0.4) x size
        lo = (shift - noised[..., 3:6] / 2 + size / 2).abs()
        hi = (shift + noised[..., 3:6] / 2 - size / 2).abs()
        assert (lo[pos] <= 0.2 * size + 1e-9).all() and (hi[pos] <= 0.2 * size + 1e-9).all()
        for face in (lo[neg], hi[neg]):
            assert (face >= 0.2 * size - 1e-9).all() and (face <= 0.4 * size + 1e-9).all()


def test_denoising_negatives_neither_see_nor_are_seen_by_the_queries(qc_cfg):
    torch.manual_seed(0)
    model = VoxelDETR(qc_cfg).eval()
    for head in model.heads:  # non-zero box heads: every layer's boxes depend on its input
        torch.nn.init.normal_(head.box.layers[-1].weight, std=0.01)
    batch = _batch(qc_cfg, model)
    with torch.no_grad():
        heads, out, groups, _ = _group_forward(model, qc_cfg, batch)
        m = groups.num_slots
        assert out["online"][0]["hidden"].shape[1] == 6 * m and out["dn_negative"] == [False] * 3 + [True] * 3
        # Move the first negative group's boxes.
        codes = groups.codes.clone()
        codes[:, 3] = _codes(codes[:, 3].shape[:-1], torch.Generator().manual_seed(4)).to(codes)
        heads2, out2, _, _ = _group_forward(model, qc_cfg, batch, dataclasses.replace(groups, codes=codes))
        # Moved query boxes.
        heads3, out3, _, _ = _group_forward(model, qc_cfg, batch, groups, ref_shift=0.05)

    def per_group(o, layer):
        return o["online"][layer]["hidden"].reshape(o["online"][layer]["hidden"].shape[0], 6, m, -1)

    for layer in range(len(heads)):
        assert torch.allclose(heads[layer]["hidden"], heads2[layer]["hidden"], atol=1e-6)  # queries do not see it
        a, b, c = per_group(out, layer), per_group(out2, layer), per_group(out3, layer)
        assert (a[:, 0] - b[:, 0]).abs().max() > 1e-4  # its positive twin (same block) does
        assert torch.allclose(a[:, [1, 2, 4, 5]], b[:, [1, 2, 4, 5]], atol=1e-6)  # the other blocks do not
        assert (heads[layer]["hidden"] - heads3[layer]["hidden"]).abs().max() > 1e-4
        assert torch.allclose(a, c, atol=1e-6)  # no group sees the queries
    # The mask behind it: queries | blocks (positive t with negative t).
    mask = group_attention_mask(2, 4, 1, torch.device("cpu"), [0, 1, 0, 1])
    allowed = ~mask
    assert allowed[:2, :2].all() and not allowed[:2, 2:].any() and not allowed[2:, :2].any()
    assert allowed[2, [2, 4]].all() and not allowed[2, [3, 5]].any() and allowed[5, [3, 5]].all()
