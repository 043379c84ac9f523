"""Voxel-DETR end to end on CPU: gradients, empty scenes, the paper config on a cropped range."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from conquer.config import LossConfig, load_config
from conquer.data.dataset import Sample, collate
from conquer.losses.criterion import SetCriterion
from conquer.models.detector import ConQueR, count_parameters
from conquer.models.proposal_queries import select_queries

REPO = Path(__file__).resolve().parents[2]


def _sample(cfg, n_vox=3000, n_gt=4, seed=0) -> Sample:
    rng = np.random.default_rng(seed)
    nx, ny, nz = cfg.voxel.grid_size
    coords = np.unique(np.stack([rng.integers(0, nz, n_vox), rng.integers(0, ny, n_vox), rng.integers(0, nx, n_vox)],
                                1), axis=0)
    feats = rng.normal(size=(len(coords), 5)).astype(np.float32)
    boxes = np.concatenate([rng.uniform(-20, 20, (n_gt, 2)), np.full((n_gt, 1), 0.9), rng.uniform(0.8, 4.5, (n_gt, 3)),
                            rng.uniform(-3, 3, (n_gt, 1))], 1).astype(np.float32)
    return Sample("s/1", coords.astype(np.int32), feats, boxes, rng.integers(0, 3, n_gt))


@pytest.fixture(scope="module")
def tiny_cfg():
    return load_config(REPO / "configs" / "voxel_detr_tiny.toml")


def _loss(model, batch):
    crit = SetCriterion(model.cfg.model, model.coder)
    out = model(batch)
    r = crit(out, batch["targets"], sum(len(t["labels"]) for t in batch["targets"]))
    return r.total, r.terms, r.indices


def test_every_parameter_gets_a_gradient(tiny_cfg):
    torch.manual_seed(0)
    model = ConQueR(tiny_cfg)
    batch = collate([_sample(tiny_cfg, seed=1), _sample(tiny_cfg, seed=2)], model.coder)
    # One step first: the zero-initialised last box layers block gradients upstream at init only.
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    _loss(model, batch)[0].backward()
    opt.step()
    opt.zero_grad()
    loss, parts, indices = _loss(model, batch)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or p.grad.abs().sum() == 0]
    assert not missing
    assert set(indices) == {"enc", "dec0", "dec1", "dec2"}
    assert all(len(q) == 4 for q, _ in indices["dec2"])


def test_empty_scenes(tiny_cfg):
    model = ConQueR(tiny_cfg)
    no_gt = dataclasses.replace(_sample(tiny_cfg, seed=3), boxes=np.zeros((0, 7), np.float32),
                                labels=np.zeros(0, np.int64))
    no_vox = dataclasses.replace(_sample(tiny_cfg, seed=4), voxel_coords=np.zeros((0, 3), np.int32),
                                 voxel_features=np.zeros((0, 5), np.float32))
    loss, _, _ = _loss(model, collate([no_gt, no_vox], model.coder))
    loss.backward()
    assert torch.isfinite(loss)
    model.eval()
    preds = model.predict(collate([no_vox], model.coder), max_detections=20)
    assert preds[0]["boxes"].shape == (20, 7) and torch.isfinite(preds[0]["boxes"]).all()


def test_predictions_are_valid_boxes(tiny_cfg):
    model = ConQueR(tiny_cfg).eval()
    pred = model.predict(collate([_sample(tiny_cfg)], model.coder), max_detections=50)[0]
    assert (pred["boxes"][:, 3:6] > 0).all() and set(pred["labels"].tolist()) <= {1, 2, 4}
    assert (pred["scores"] >= 0).all() and (pred["scores"] <= 1).all()
    r = tiny_cfg.voxel.point_cloud_range
    assert (pred["boxes"][:, 0] >= r[0]).all() and (pred["boxes"][:, 0] <= r[3]).all()


def test_paper_config_forward_on_a_cropped_range():
    """The paper-size network (channels, layers, 1000 queries, 0.1 m voxels) on a 30 m crop of the range."""
    cfg = load_config(REPO / "configs" / "voxel_detr_wod.toml")
    cropped = dataclasses.replace(
        cfg, voxel=dataclasses.replace(cfg.voxel, point_cloud_range=(-15.2, -15.2, -2.0, 15.2, 15.2, 4.0)))
    torch.manual_seed(0)
    model = ConQueR(cropped).eval()
    parts = count_parameters(model)
    # The released code's R18 layout (res2_out is not built: P3 never reads res2's map).
    assert 12e6 < parts["total"] < 20e6 and parts["backbone"] == 9_576_176 - (64 * 64 * 3 + 2 * 64)
    with torch.no_grad():
        out = model(collate([_sample(cropped, n_vox=20000)], model.coder))
    assert out.heads[-1].logits.shape == (1, 1000, 3)
    assert out.enc.logits.shape[1] == 38 * 38  # 304 x 304 grid / 8


def test_extra_query_groups_do_not_change_the_queries(tiny_cfg):
    """The Query Contrast hook: extra groups behind an attention mask leave the queries' outputs alone."""
    torch.manual_seed(0)
    model = ConQueR(tiny_cfg).eval()
    # Non-zero box heads so that every layer's refinement depends on its input.
    for head in model.decoder.heads:
        torch.nn.init.normal_(head.box.layers[-1].weight, std=0.01)
    batch = collate([_sample(tiny_cfg, seed=5)], model.coder)
    with torch.no_grad():
        memory, enc = model.proposals(model.bev(batch))
        q = 30
        ref = enc.codes[:, :q].detach()
        cls_part = enc.logits[:, :q, :1].sigmoid().expand(-1, -1, 3)
        plain = model.decoder(memory, ref, cls_part)
        g = 7
        extra_ref = torch.rand(1, g, 8)
        mask = torch.zeros(q + g, q + g, dtype=torch.bool)
        mask[:q, q:] = True  # queries never see the group
        mask[q:, :q] = True  # the group sees only itself
        extra_cls = torch.rand(1, g, 3)
        grouped = model.decoder(memory, torch.cat([ref, extra_ref], 1), torch.cat([cls_part, extra_cls], 1),
                                mask=mask)
    assert len(grouped) == len(plain) == tiny_cfg.model.transformer.decoder_layers
    for a, b in zip(plain, grouped):
        assert b.logits.shape[1] == q + g and b.embed.shape[-1] == 3 + 8
        for key in ("logits", "codes", "embed", "hidden"):
            assert (getattr(a, key) - getattr(b, key)[:, :q]).abs().max() <= 1e-5
    # Without the mask the group does change the queries (the test can fail).
    with torch.no_grad():
        unmasked = model.decoder(memory, torch.cat([ref, extra_ref], 1), torch.cat([cls_part, extra_cls], 1))
    assert (plain[-1].logits - unmasked[-1].logits[:, :q]).abs().max() > 1e-4


def test_select_queries_topk_and_local_max():
    # One 4 x 4 map: a bump at (1, 1) with a high neighbour, a lone peak at (3, 3).
    grid = -5.0 - 0.01 * torch.arange(16.0).reshape(4, 4)  # background without plateaus
    grid[1, 1], grid[1, 2], grid[0, 1] = 3.0, 2.5, 2.0
    grid[3, 3] = 1.0
    logits = grid.flatten()[None]
    top = select_queries(logits, (4, 4), 3, "topk")[0].tolist()
    assert top == [5, 6, 1]  # the bump's three cells
    lm = select_queries(logits, (4, 4), 4, "local_max")[0].tolist()
    assert lm[:2] == [5, 15]  # the two peaks first, by score
    assert lm[2:] == [6, 1]  # then the rest by score
    assert select_queries(logits, (4, 4), 100, "local_max").shape == (1, 16)


def test_select_queries_nms_keeps_adjacent_small_objects():
    logits = -5.0 - 0.01 * torch.arange(16.0)
    boxes = torch.zeros(16, 7)
    boxes[:, 0] = torch.arange(16.0) * 20.0  # background cells: far apart
    boxes[:, 3:6] = 1.0
    logits[5], boxes[5] = 3.0, torch.tensor([0.0, 0.0, 1.0, 4.5, 1.9, 1.6, 0.1])  # a vehicle
    logits[6], boxes[6] = 2.5, torch.tensor([0.5, 0.1, 1.0, 4.4, 1.9, 1.6, 0.0])  # its duplicate
    logits[1], boxes[1] = 2.0, torch.tensor([100.0, 10.0, 1.0, 0.7, 0.7, 1.7, 0.0])  # two pedestrians,
    logits[2], boxes[2] = 1.5, torch.tensor([101.2, 10.0, 1.0, 0.7, 0.7, 1.7, 0.0])  # one cell apart
    order = select_queries(logits[None], (4, 4), 16, "nms", boxes[None], nms_iou=0.3, candidates=4)[0].tolist()
    assert order[:3] == [5, 1, 2]
    assert order[-1] == 6  # suppressed: after every survivor
    assert sorted(order) == list(range(16))
    few = select_queries(logits[None], (4, 4), 2, "nms", boxes[None], nms_iou=0.3, candidates=2)[0].tolist()
    assert few == [5, 1]  # candidates = the best 4 cells; 6 suppressed among them
    with pytest.raises(ValueError, match="proposal boxes"):
        select_queries(logits[None], (4, 4), 4, "nms")


def test_axis_heading_with_direction_classifier(tiny_cfg):
    loss_cfg = dataclasses.replace(tiny_cfg.model.loss, heading_regression="axis")
    mlp = dataclasses.replace(tiny_cfg.model.direction, head="mlp")  # the box MLP's direction slot
    cfg = dataclasses.replace(tiny_cfg, model=dataclasses.replace(tiny_cfg.model, loss=loss_cfg, direction=mlp))
    torch.manual_seed(0)
    model = ConQueR(cfg)
    batch = collate([_sample(cfg, seed=1)], model.coder)
    crit = SetCriterion(cfg.model, model.coder)
    result = crit(model(batch), batch["targets"], 4)
    loss, parts = result.total, result.terms
    assert {f"{h}/direction" for h in ("enc", "dec0", "dec1", "dec2")} <= set(parts)
    loss.backward()
    assert model.decoder.heads[-1].box.layers[-1].weight.grad[7].abs().sum() > 0  # the direction logit learns
    # The last head's direction logit turns predicted boxes by pi and changes nothing else.
    model.eval()
    last = model.decoder.heads[-1].box.layers[-1]
    with torch.no_grad():
        last.bias[7] = -20.0
        keep = model.predict(batch, max_detections=30)[0]
        last.bias[7] = 20.0
        turn = model.predict(batch, max_detections=30)[0]
    torch.testing.assert_close(keep["boxes"][:, :6], turn["boxes"][:, :6])
    torch.testing.assert_close(keep["scores"], turn["scores"])
    diff = torch.remainder(turn["boxes"][:, 6] - keep["boxes"][:, 6], 2 * torch.pi)
    torch.testing.assert_close(diff, torch.full_like(diff, torch.pi), atol=1e-5, rtol=0)
    assert (turn["boxes"][:, 6].abs() <= torch.pi + 1e-6).all()


def test_select_queries_nms_keeps_frames_apart():
    # Two frames with the same boxes: each frame's selection is its own (no suppression
    # across frames), and equals the selection of that frame alone.
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 64, generator=g)
    boxes = torch.cat([torch.rand(1, 64, 2, generator=g) * 20, torch.ones(1, 64, 1),
                       torch.full((1, 64, 3), 2.0), torch.zeros(1, 64, 1)], -1)
    alone = select_queries(logits, (8, 8), 10, "nms", boxes, nms_iou=0.1, candidates=3)
    both = select_queries(torch.cat([logits, logits - 3.0]), (8, 8), 10, "nms", torch.cat([boxes, boxes]),
                          nms_iou=0.1, candidates=3)
    assert both[0].tolist() == alone[0].tolist() == both[1].tolist()
    topk = logits.topk(10, dim=1).indices
    assert alone[0].tolist() != topk[0].tolist()  # overlapping boxes were suppressed


def _record_decoder_inputs(model) -> tuple[list[dict], list]:
    """Hooks recording per decoder layer the self-attention (q, k, v) [B, Q, C] each, the
    cross-attention query and the content after self-attention (norm1's output)."""
    seen = [{} for _ in model.decoder.layers]
    handles = []
    for rec, layer in zip(seen, model.decoder.layers):
        handles.append(layer.self_attn.register_forward_pre_hook(lambda m, a, rec=rec: rec.update(qkv=a[:3])))
        handles.append(layer.cross_attn.register_forward_pre_hook(lambda m, a, rec=rec: rec.update(cross=a[0])))
        handles.append(layer.norm1.register_forward_hook(lambda m, a, o, rec=rec: rec.update(content=o)))
    return seen, handles


def _decode_recorded(model, memory, ref, cls_part) -> tuple[list[dict], list[dict], list[torch.Tensor]]:
    """(layer outputs, recorded inputs, each layer's box embedding)."""
    seen, handles = _record_decoder_inputs(model)
    try:
        outs = model.decoder(memory, ref, cls_part)
    finally:
        for h in handles:
            h.remove()
    refs = [ref] + [o.codes for o in outs[:-1]]
    classes = [cls_part] + [o.logits.sigmoid() for o in outs[:-1]]
    embs = [mlp(torch.cat([c, r], -1)) for mlp, c, r in zip(model.decoder.box_embed, classes, refs)]
    return outs, seen, embs


def test_box_embedding_is_a_positional_term(tiny_cfg):
    """Default (released code): after the first layer the box embedding is added to the
    self-attention queries / keys and the cross-attention query, never to the values or the
    residual stream; at the first layer (empty content) it is the content. ``"residual"``
    adds it into the content before every layer."""
    from conquer.config import TransformerConfig

    assert TransformerConfig().box_embedding == "positional"
    tiny_cfg = dataclasses.replace(tiny_cfg, model=dataclasses.replace(
        tiny_cfg.model, transformer=dataclasses.replace(tiny_cfg.model.transformer, box_embedding="positional")))
    torch.manual_seed(0)
    model = ConQueR(tiny_cfg).eval()
    batch = collate([_sample(tiny_cfg, seed=5)], model.coder)
    close = torch.testing.assert_close
    with torch.no_grad():
        memory, enc = model.proposals(model.bev(batch))
        _, ref, cls_part = model.queries(memory, enc)
        outs, seen, embs = _decode_recorded(model, memory, ref, cls_part)
    q, k, v = seen[0]["qkv"]
    for x in (q, k, v):
        close(x, embs[0])
    close(seen[0]["cross"], seen[0]["content"])
    for i in range(1, len(outs)):
        q, k, v = seen[i]["qkv"]
        close(v, outs[i - 1].hidden)  # the values: the content alone
        close(q, outs[i - 1].hidden + embs[i])
        close(k, q)
        close(seen[i]["cross"], seen[i]["content"] + embs[i])
    # "residual", same weights: the same first layer, then the embedding in the values.
    t = dataclasses.replace(tiny_cfg.model.transformer, box_embedding="residual")
    res_model = ConQueR(dataclasses.replace(tiny_cfg, model=dataclasses.replace(tiny_cfg.model, transformer=t)))
    res_model.load_state_dict(model.state_dict())
    res_model.eval()
    with torch.no_grad():
        res, res_seen, res_embs = _decode_recorded(res_model, memory, ref, cls_part)
    close(res[0].hidden, outs[0].hidden)
    for i in range(1, len(res)):
        q, k, v = res_seen[i]["qkv"]
        close(v, res[i - 1].hidden + res_embs[i])
        close(q, v)
        close(res_seen[i]["cross"], res_seen[i]["content"])
    assert (res[-1].hidden - outs[-1].hidden).abs().max() > 1e-2


def test_encoder_loss_matches_among_the_queries(tiny_cfg):
    """Default (released code): the encoder head's GTs are matched to cells that became queries."""
    assert LossConfig().encoder_matching == "topk"
    tiny_cfg = dataclasses.replace(tiny_cfg, model=dataclasses.replace(
        tiny_cfg.model, loss=dataclasses.replace(tiny_cfg.model.loss, encoder_matching="topk")))
    torch.manual_seed(0)
    model = ConQueR(tiny_cfg)
    batch = collate([_sample(tiny_cfg, seed=1), _sample(tiny_cfg, seed=2)], model.coder)
    out = model(batch)
    crit = SetCriterion(tiny_cfg.model, model.coder)
    indices = crit(out, batch["targets"], 8).indices
    for b, (cells, _) in enumerate(indices["enc"]):
        assert len(cells) == 4 and set(cells.tolist()) <= set(out.query_index[b].tolist())


def _layer1_box_backward(cfg, look_twice: bool) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
    """(grad of layer 0's box head, of layer 1's, layer 1's boxes) after back-propagating layer 1's boxes."""
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, transformer=dataclasses.replace(cfg.model.transformer, look_forward_twice=look_twice)))
    torch.manual_seed(0)
    model = ConQueR(cfg)
    for head in model.decoder.heads:  # non-zero box heads, so that every layer's delta depends on its input
        torch.nn.init.normal_(head.box.layers[-1].weight, std=0.01)
    batch = collate([_sample(cfg, seed=7)], model.coder)
    memory, enc = model.proposals(model.bev(batch))
    _, ref, cls_part = model.queries(memory, enc)
    heads = model.decoder(memory, ref, cls_part)
    heads[1].codes.sum().backward()
    first, second = (h.box.layers[-1].weight.grad for h in model.decoder.heads[:2])
    return first, second, heads[1].codes


def test_look_forward_twice_trains_the_previous_layers_box(tiny_cfg):
    """With look forward twice (released code) layer 1's box loss reaches layer 0's box head
    through the box layer 1 refines; without it layer 0's box is detached there. The boxes
    themselves are the same either way."""
    grad0, grad1, boxes = _layer1_box_backward(tiny_cfg, True)
    assert grad0 is not None and grad0.abs().sum() > 0 and grad1.abs().sum() > 0
    grad0_off, grad1_off, boxes_off = _layer1_box_backward(tiny_cfg, False)
    assert grad0_off is None or grad0_off.abs().sum() == 0
    torch.testing.assert_close(boxes, boxes_off, rtol=0, atol=0)
    torch.testing.assert_close(grad1, grad1_off, rtol=0, atol=0)


def test_a_checkpoint_with_the_earlier_parameter_names_loads(tmp_path):
    """Before the decoder was one module its parts were top-level (decoder_layers, query_pos, heads):
    such a checkpoint reads into today's names, every tensor in its place."""
    from conquer.checkpoint import RENAMED_PREFIXES, load_checkpoint, save_checkpoint

    cfg = load_config(REPO / "configs" / "conquer_tiny.toml")
    torch.manual_seed(0)
    model = ConQueR(cfg)
    now = model.state_dict()

    def earlier(key: str) -> str:
        for old, new in RENAMED_PREFIXES:
            if key.startswith(new):
                return old + key[len(new):]
        return key

    old = {earlier(k): v for k, v in now.items()}
    assert {"decoder_layers.0.norm1.weight", "query_pos.0.layers.0.bias", "heads.2.box.layers.2.weight",
            "ema_decoder.decoder_layers.0.norm1.weight", "ema_decoder.heads.0.cls.layers.0.bias"} <= set(old)
    state = load_checkpoint(save_checkpoint(tmp_path / "old.pt", {"model": old}))
    assert list(state["model"]) == list(now)
    torch.manual_seed(1)
    fresh = ConQueR(cfg)
    fresh.load_state_dict(state["model"])  # strict: every name known, none missing
    assert all(torch.equal(v, now[k]) for k, v in fresh.state_dict().items())
