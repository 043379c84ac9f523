"""ConQueR on top of Voxel-DETR: GT groups leave the queries alone, gradients reach h, g and
the online decoder but not the EMA copy, the noise stays in its bounds, every switch
changes the computation."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from conquer.config import NoisedGTConfig, load_config
from conquer.data.dataset import collate
from conquer.losses.criterion import SetCriterion
from conquer.losses.query_contrast import query_contrast_loss
from conquer.models.detector import ConQueR
from conquer.models.ema_decoder import ema_update
from conquer.models.gt_groups import group_attention_mask, make_groups
from tests.models.test_detector import _sample

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def qc_cfg():
    return load_config(REPO / "configs" / "conquer_tiny.toml")


def _with(cfg, section="query_contrast", **changes):
    """``cfg`` with ``changes`` in ``model.<section>``."""
    return dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, **{section: dataclasses.replace(getattr(cfg.model, section), **changes)}))


def _groups(targets, coder, dtype, negatives=True, originals=False, **noise):
    return make_groups(targets, NoisedGTConfig(**noise), coder, 3, dtype, negatives=negatives, originals=originals)


def _batch(cfg, model):
    return collate([_sample(cfg, n_gt=5, seed=1), _sample(cfg, n_gt=3, seed=2)], model.coder)


def _loss(cfg, model, batch, seed=0):
    torch.manual_seed(seed)  # the same noised groups for every variant
    crit = SetCriterion(cfg.model, model.coder)
    out = model(batch)
    r = crit(out, batch["targets"], sum(len(t["labels"]) for t in batch["targets"]))
    return (r.total, r.terms, r.indices), out


def test_config_is_voxel_detr_plus_contrast(qc_cfg):
    base = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    qc, dn = qc_cfg.model.query_contrast, qc_cfg.model.denoising
    assert qc.enabled and dn.enabled and not base.model.query_contrast.enabled and not base.model.denoising.enabled
    assert qc_cfg.model.method == "ConQueR" and base.model.method == "Voxel-DETR"
    assert dataclasses.replace(qc_cfg, name=base.name, model=dataclasses.replace(
        qc_cfg.model, query_contrast=base.model.query_contrast, denoising=base.model.denoising)) == base


def test_groups_do_not_change_the_query_outputs(qc_cfg):
    torch.manual_seed(0)
    model = ConQueR(qc_cfg).train()
    batch = _batch(qc_cfg, model)
    with torch.no_grad():
        with_groups = model(batch)
        without = model({**batch, "targets": None})
    assert with_groups.gt_groups is not None and without.gt_groups is None and without.denoising is None
    assert with_groups.denoising.layers[0].logits.shape[1] == 2 * 3 * 5  # T = 3 groups + negatives, 5 slots
    for a, b in zip(with_groups.heads, without.heads):
        for key in ("logits", "codes", "embed"):
            assert (getattr(a, key) - getattr(b, key)).abs().max() <= 1e-5
    # Inference is Voxel-DETR's: no groups in eval mode.
    model.eval()
    with torch.no_grad():
        out = model(batch)
        assert out.gt_groups is None and out.denoising is None and out.query_contrast is None


def test_gradients_reach_h_g_and_the_online_decoder_not_the_ema(qc_cfg):
    torch.manual_seed(0)
    model = ConQueR(qc_cfg)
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
    for prefix in ("query_contrast.h.", "query_contrast.g.", "decoder.layers.", "decoder.heads.", "decoder.box_embed."):
        params = [p for n, p in named.items() if n.startswith(prefix)]
        assert params and all(p.grad is not None and p.grad.abs().sum() > 0 for p in params), prefix
    ema = [p for n, p in named.items() if n.startswith("ema_decoder.")]
    assert ema and all(p.grad is None and not p.requires_grad for p in ema)
    # The optimiser never sees the EMA copy.
    from conquer.train.optim import parameter_groups

    ids = {id(p) for g in parameter_groups(model, qc_cfg.train.optim) for p in g["params"]}
    assert not ids & {id(p) for p in ema}


def test_ema_update_rule(qc_cfg):
    torch.manual_seed(0)
    model = ConQueR(qc_cfg)
    with torch.no_grad():
        for p in model.decoder.layers.parameters():
            p.add_(torch.randn_like(p))
    ema_before = [p.clone() for p in model.ema_decoder.layers.parameters()]
    ema_update(model.ema_decoder, model.decoder, 0.9)
    for e0, e, o in zip(ema_before, model.ema_decoder.layers.parameters(), model.decoder.layers.parameters()):
        assert torch.allclose(e, 0.9 * e0 + 0.1 * o, atol=1e-6)
    ema_update(model.ema_decoder, model.decoder, 0.0)  # momentum 0: the online decoder itself
    assert all(torch.equal(e, o) for e, o in zip(model.ema_decoder.parameters(), model.decoder.parameters()))


@pytest.mark.parametrize("denoising,negative_groups,include,multi,want", [
    (True, True, False, True, ([False] * 3 + [True] * 3, [True] * 6)),
    (True, False, False, True, ([False] * 3, [True] * 3)),
    (False, True, False, True, ([False] * 3, [True] * 3)),  # nothing trains negatives without the denoising
    (True, True, True, True, ([False] * 3 + [True] * 3 + [False], [True] * 6 + [False])),
    (True, True, False, False, ([False] * 3 + [True] * 3 + [False], [True] * 6 + [False])),  # originals: the positives
])
def test_the_model_asks_for_the_groups_its_losses_use(qc_cfg, denoising, negative_groups, include, multi, want):
    cfg = _with(_with(qc_cfg, "denoising", enabled=denoising, negative_groups=negative_groups),
                include_original_gts=include, multi_positive=multi)
    torch.manual_seed(0)
    model = ConQueR(cfg).train()
    with torch.no_grad():
        out = model(_batch(cfg, model))
    assert (out.gt_groups.negative, out.gt_groups.noised) == want


def test_positives_from_each_layer_or_the_last(qc_cfg):
    torch.manual_seed(0)
    model = ConQueR(qc_cfg)
    batch = _batch(qc_cfg, model)
    for positives in ("each_layer", "last_layer"):
        cfg = _with(qc_cfg, positives=positives)
        (_, parts, indices), out = _loss(cfg, model, batch)
        c = out.query_contrast
        for layer in range(3):
            match = indices[f"dec{layer}" if positives == "each_layer" else "dec2"]
            b, _, e = c.gt_embed[layer].shape
            want = query_contrast_loss(c.query_embed[layer], c.gt_embed[layer].reshape(b, 3, -1, e),
                                       out.gt_groups.valid, match, cfg.model.query_contrast, 8.0)
            assert abs(parts[f"qc{layer}"].item() - want.item()) < 1e-6


@pytest.mark.parametrize("section,change", [
    ("query_contrast", {"projection": "none"}), ("query_contrast", {"projection": "both"}),
    ("query_contrast", {"layer": "last_decoder"}), ("query_contrast", {"layer": "second_last_ffn"}),
    ("noised_gts", {"groups": 1}), ("query_contrast", {"include_original_gts": True}),
    ("query_contrast", {"multi_positive": False}), ("query_contrast", {"similarity": "giou"}),
    ("noised_gts", {"box_noise": "corners"}), ("noised_gts", {"label_flip_prob": 0.0}),
    ("query_contrast", {"embed_input": "delta"}), ("denoising", {"negative_groups": False}),
    ("denoising", {"bbox_weight": 4.0}), ("denoising", {"cls_weight": 2.0}),
])
def test_each_model_switch_changes_the_computation(qc_cfg, section, change):
    def run(cfg):
        torch.manual_seed(0)
        model = ConQueR(cfg)
        (loss, parts, _), out = _loss(cfg, model, _batch(cfg, model))
        return float(loss), parts, out
    base_loss, _, _ = run(qc_cfg)
    loss, parts, out = run(_with(qc_cfg, section, **change))
    assert abs(loss - base_loss) > 1e-6
    if "multi_positive" in change:
        assert out.query_contrast.groups == [6]  # the original GTs only (after 3 positives, 3 negatives)
    if "projection" in change:
        model = ConQueR(_with(qc_cfg, section, **change))
        assert (model.query_contrast.g is None) == (change["projection"] == "none")


@pytest.mark.parametrize("component,prefix", [("query_contrast", "qc"), ("denoising", "dn")])
def test_components_switch_off(qc_cfg, component, prefix):
    torch.manual_seed(0)
    cfg = _with(qc_cfg, component, enabled=False)
    model = ConQueR(cfg)
    (_, parts, _), out = _loss(cfg, model, _batch(cfg, model))
    assert not any(k.startswith(prefix) for k in parts)
    other = "dn" if prefix == "qc" else "qc"
    assert any(k.startswith(other) for k in parts)


def test_embedding_mlps_exist_only_when_used_and_stay_in_the_graph_without_gts(qc_cfg):
    assert ConQueR(_with(qc_cfg, similarity="giou")).query_contrast.h is None
    off = ConQueR(_with(qc_cfg, enabled=False))
    assert off.query_contrast is None and off.ema_decoder is None
    torch.manual_seed(0)
    model = ConQueR(qc_cfg)
    sample = _sample(qc_cfg, n_gt=0, seed=3)
    batch = collate([sample, sample], model.coder)
    (loss, parts, _), out = _loss(qc_cfg, model, batch)
    assert out.gt_groups is None and not any(k.startswith(("qc", "dn")) for k in parts)
    loss.backward()
    # DDP needs the same parameters in every rank's graph: h and g take part with a zero gradient.
    for p in list(model.query_contrast.h.parameters()) + list(model.query_contrast.g.parameters()):
        assert p.grad is not None and p.grad.abs().sum() == 0


def test_direction_loss_on_the_queries_not_on_the_noised_copies(qc_cfg):
    # A noised copy keeps its GT's heading, so its direction target would always be "do not
    # turn": the denoising loss leaves the direction head out. (The tiny configs' "points"
    # head reads the last layer's boxes and the GT boxes.)
    assert qc_cfg.model.loss.heading_regression == "axis" and qc_cfg.model.direction.head == "points"
    torch.manual_seed(0)
    model = ConQueR(qc_cfg)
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
    from conquer.models.prediction_head import PredictionHead

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    head = PredictionHead(16, 3)
    torch.nn.init.normal_(head.box.layers[-1].weight, std=0.1)
    hidden = torch.randn(2, 5, 16, generator=g)
    a, b = head(hidden, _codes((2, 5), g)), head(hidden, _codes((2, 5), g))
    assert (a.embed - b.embed).abs().max() > 0.05
    assert torch.equal(a.embed, torch.cat([a.logits, a.codes], -1))
    assert torch.equal(a.box_mlp_out, b.box_mlp_out) and torch.equal(a.logits, b.logits)
    # Both sides of the contrast use it: queries and GT copies embed logits + codes.
    model = ConQueR(qc_cfg)
    (_, _, _), out = _loss(qc_cfg, model, _batch(qc_cfg, model))
    for layer, h in enumerate(out.heads):
        want = model.query_contrast.embed_queries(torch.cat([h.logits, h.codes], -1))
        assert torch.allclose(out.query_contrast.query_embed[layer], want, atol=1e-6)
    # The ablation's input: logits + the raw box MLP output, blind to the reference box.
    delta_qc = ConQueR(_with(qc_cfg, embed_input="delta")).query_contrast
    assert torch.equal(delta_qc.features(a), delta_qc.features(b))
    assert torch.equal(delta_qc.features(a), torch.cat([a.logits, a.box_mlp_out], -1))


def _group_forward(model, cfg, batch, groups=None, ref_shift=0.0):
    """The groups' decoding on one batch: (query outputs, denoising output, contrast output, groups, memory)."""
    memory, enc = model.proposals(model.bev(batch))
    _, ref, cls_part = model.queries(memory, enc)
    if groups is None:
        torch.manual_seed(0)
        groups = _groups(batch["targets"], model.coder, memory.dtype)
    ref = torch.cat([(ref[..., :6] + ref_shift).clamp(0.01, 0.99), ref[..., 6:]], -1)
    heads, dn = model.decode_with_groups(memory, ref, cls_part, groups)
    return heads, dn, model.query_contrast_sides(memory, heads, groups), groups, memory


def test_gt_side_is_the_online_head_without_gradient_on_the_ema_hidden_states(qc_cfg):
    torch.manual_seed(0)
    model = ConQueR(qc_cfg).eval()  # eval: BN statistics fixed, so the recomputation below matches
    with torch.no_grad():  # online heads away from their EMA copy (an EMA lags behind)
        for p in model.decoder.heads.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    batch = _batch(qc_cfg, model)
    _, _, out, groups, memory = _group_forward(model, qc_cfg, batch)
    cg = out.groups
    codes, cls = groups.select(cg)
    mask = group_attention_mask(0, len(cg), groups.num_slots, codes.device)
    with torch.no_grad():
        ema = model.ema_decoder(memory, codes, cls, mask=mask)
    refs = [codes] + [e.codes for e in ema[:-1]]  # each EMA layer's input box
    qc = model.query_contrast
    for layer, (e, r) in enumerate(zip(ema, refs)):
        online = model.decoder.heads[layer](e.hidden, r)
        want = qc.embed_gts(torch.cat([online.logits, online.codes], -1))
        assert torch.allclose(out.gt_embed[layer], want, atol=1e-5)
        ema_head = qc.embed_gts(torch.cat([e.logits, e.codes], -1))
        assert (out.gt_embed[layer] - ema_head).abs().max() > 1e-4  # the two heads differ here
        assert torch.allclose(out.ema_codes[layer], online.codes)
    # No gradient from the GT side into the head (h still learns from both sides).
    gt_side = sum(e.sum() for e in out.gt_embed)
    grads = torch.autograd.grad(gt_side, list(model.decoder.heads.parameters()) + list(qc.h.parameters()),
                                allow_unused=True)
    n_head = len(list(model.decoder.heads.parameters()))
    assert all(gr is None for gr in grads[:n_head]) and all(gr is not None for gr in grads[n_head:])
    # The switch: the EMA copy of the heads (as before).
    cfg = _with(qc_cfg, gt_head="ema")
    qc.cfg = cfg.model.query_contrast
    _, _, out, _, _ = _group_forward(model, cfg, batch, groups)
    for layer, e in enumerate(ema):
        want = qc.embed_gts(torch.cat([e.logits, e.codes], -1))
        assert torch.allclose(out.gt_embed[layer], want, atol=1e-5)


def test_denoising_negatives_neither_see_nor_are_seen_by_the_queries(qc_cfg):
    torch.manual_seed(0)
    model = ConQueR(qc_cfg).eval()
    for head in model.decoder.heads:  # non-zero box heads: every layer's boxes depend on its input
        torch.nn.init.normal_(head.box.layers[-1].weight, std=0.01)
    batch = _batch(qc_cfg, model)
    with torch.no_grad():
        heads, out, _, groups, _ = _group_forward(model, qc_cfg, batch)
        m = groups.num_slots
        assert out.layers[0].hidden.shape[1] == 6 * m and out.negative == [False] * 3 + [True] * 3
        # Move the first negative group's boxes.
        codes = groups.codes.clone()
        codes[:, 3] = _codes(codes[:, 3].shape[:-1], torch.Generator().manual_seed(4)).to(codes)
        heads2, out2, _, _, _ = _group_forward(model, qc_cfg, batch, dataclasses.replace(groups, codes=codes))
        # Moved query boxes.
        heads3, out3, _, _, _ = _group_forward(model, qc_cfg, batch, groups, ref_shift=0.05)

    def per_group(o, layer):
        return o.layers[layer].hidden.reshape(o.layers[layer].hidden.shape[0], 6, m, -1)

    for layer in range(len(heads)):
        assert torch.allclose(heads[layer].hidden, heads2[layer].hidden, atol=1e-6)  # queries do not see it
        a, b, c = per_group(out, layer), per_group(out2, layer), per_group(out3, layer)
        assert (a[:, 0] - b[:, 0]).abs().max() > 1e-4  # its positive twin (same block) does
        assert torch.allclose(a[:, [1, 2, 4, 5]], b[:, [1, 2, 4, 5]], atol=1e-6)  # the other blocks do not
        assert (heads[layer].hidden - heads3[layer].hidden).abs().max() > 1e-4
        assert torch.allclose(a, c, atol=1e-6)  # no group sees the queries
    # The mask behind it: queries | blocks (positive t with negative t).
    mask = group_attention_mask(2, 4, 1, torch.device("cpu"), [0, 1, 0, 1])
    allowed = ~mask
    assert allowed[:2, :2].all() and not allowed[:2, 2:].any() and not allowed[2:, :2].any()
    assert allowed[2, [2, 4]].all() and not allowed[2, [3, 5]].any() and allowed[5, [3, 5]].all()
