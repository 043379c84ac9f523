"""Every config key docs/fidelity.md names is live: flipped to each of its other values, what
the key should change does change (the loss and gradients on a fixed batch, the voxels, a
training sample, the GT database, the predictions kept, the optimiser's steps, the run's
schedule), and the cheap outputs it should not touch stay the same.

The context is the paper-size ConQueR config shrunk to CPU size (a 25.6 m square, narrow
layers, few queries and a voxel cap that binds), so that every switch has something to act
on: two frames with different GT counts (padding slots), the EMA decoder apart from the
online one, and a GT count normaliser unlike the local one (as on a second rank).
"""

from __future__ import annotations

import dataclasses
import typing
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import torch

from conquer.config import config_from_dict, load_config
from tests.models.test_paper_configs import table_keys

REPO = Path(__file__).resolve().parents[2]

#: The paper-size config shrunk to CPU size: every key here is a size, none a recipe choice.
SHRINK = {
    "voxel": {"point_cloud_range": [-12.8, -12.8, -2.0, 12.8, 12.8, 4.0]},
    "model": {"max_voxels_train": 300, "max_voxels_eval": 300,
              "backbone": {"stem_channels": [8, 8, 16], "stage_channels": [16, 32, 64], "fpn_channels": 32},
              "transformer": {"d_model": 32, "ffn_dim": 64, "num_queries": 40}},
}

#: The value a key flips to, where "the other choices" (Literal, bool) or "twice" do not apply or are invalid.
FLIPS: dict[str, list[dict]] = {
    "model.backbone.bev_stride": [{"model.backbone.bev_stride": 4}],
    "model.backbone.blocks_per_stage": [{"model.backbone.blocks_per_stage": [1, 1, 1]}],
    "model.backbone.stage_channels": [{"model.backbone.stage_channels": [8, 16, 32]}],
    "model.backbone.stem_channels": [{"model.backbone.stem_channels": [8, 16]}],
    "model.backbone.stem_stride": [{"model.backbone.stem_stride": 1}],
    "model.backbone.fpn_channels": [{"model.backbone.fpn_channels": 64, "model.transformer.d_model": 64}],
    "model.transformer.d_model": [{"model.backbone.fpn_channels": 64, "model.transformer.d_model": 64}],
    "model.transformer.num_heads": [{"model.transformer.num_heads": 4}],
    "model.transformer.box_points": [{"model.transformer.box_points": 3}],
    "model.transformer.decoder_layers": [{"model.transformer.decoder_layers": 2}],
    "model.transformer.encoder_layers": [{"model.transformer.encoder_layers": 2}],
    "model.noised_gts.groups": [{"model.noised_gts.groups": 2}],
    "model.backbone.bn_eps": [{"model.backbone.bn_eps": 0.1}],
    # 0..8 build the same network on a 40-voxel-tall grid (docs/fidelity.md, "height into
    # channels"): active voxels keep their indices and the folded heights stay 3 / 2; 9 folds 4.
    "model.backbone.z_pad": [{"model.backbone.z_pad": 9}],
    "model.ema.momentum": [{"model.ema.momentum": 0.5}],
    # The code's 4 moves no match of this small problem.
    "model.matcher.heading_cost": [{"model.matcher.heading_cost": 40.0}],
    "model.query_contrast.tau": [{"model.query_contrast.tau": 0.2}],
    "model.noised_gts.label_flip_prob": [{"model.noised_gts.label_flip_prob": 0.1}],
    "voxel.point_cloud_range": [{"voxel.point_cloud_range": [-9.6, -9.6, -2.0, 9.6, 9.6, 4.0]}],
    "voxel.voxel_size": [{"voxel.voxel_size": [0.2, 0.2, 0.15]}],
    "voxel.returns": [{"voxel.returns": [1]}],
    "voxel.max_points_per_voxel": [{"voxel.max_points_per_voxel": 2}],
    "prepare.gt_database_classes": [{"prepare.gt_database_classes": ["Vehicle"]}],
    "prepare.gt_database_frame_step": [{"prepare.gt_database_frame_step": [4, 2, 1]}],
    "prepare.gt_database_min_points": [{"prepare.gt_database_min_points": 50}],
    "train.augment.gt_aug_samples": [{"train.augment.gt_aug_samples": [3, 3, 3]}],
    "train.augment.gt_aug_min_points": [{"train.augment.gt_aug_min_points": 200}],
    "train.augment.flip_axes": [{"train.augment.flip_axes": ["x"]}],
    "train.augment.flip_prob": [{"train.augment.flip_prob": 1.0}],
    "train.augment.rotation_range": [{"train.augment.rotation_range": [-0.1, 0.1]}],
    "train.augment.scale_range": [{"train.augment.scale_range": [0.95, 1.05]}],
    "train.optim.betas": [{"train.optim.betas": [0.5, 0.9]}],
    "train.optim.momentum_range": [{"train.optim.momentum_range": [0.5, 0.6]}],
    "train.optim.eps": [{"train.optim.eps": 1e-2}],
    "train.optim.grad_clip": [{"train.optim.grad_clip": 1.0}],
    "train.optim.offset_lr_mult": [{"train.optim.offset_lr_mult": 0.1}],
    "predict.top_n": [{"predict.top_n": 1000}],
    "predict.score_floor": [{"predict.score_floor": 0.01}],
}

#: Which output a key of a section must change (the longest matching prefix decides).
TARGETS = {
    "voxel.": "voxels", "voxel.returns": "frame",
    "model.": "loss", "model.backbone.bn_momentum": "bn", "model.ema.momentum": "ema",
    "model.max_voxels_train": "train_sample", "model.max_voxels_eval": "eval_sample",
    "model.voxel_cap_rule": "train_sample", "model.matcher.": "matching",
    "prepare.": "gt_database", "train.augment.": "train_sample", "train.augment.gt_aug_fade_epochs": "schedule",
    "train.augment.gt_aug_remove_points": "gt_aug_paste",
    "train.epochs": "schedule", "train.batch_size": "schedule", "train.optim.": "optim", "train.amp": "amp",
    "predict.": "predict",
}
#: Outputs computed for every flip (cheap); a flip must leave those it does not target alone.
CHEAP = ("voxels", "frame", "train_sample", "gt_aug_paste", "eval_sample", "gt_database", "predict", "optim",
         "schedule", "amp", "matching")
#: What a model or voxel key may change besides its target (one forward computes them all).
MODEL_OUTPUTS = ("loss", "bn", "ema")


def target_of(key: str) -> str:
    return TARGETS[max((p for p in TARGETS if key == p or (p.endswith(".") and key.startswith(p))), key=len)]


def _get(d: dict, key: str):
    for part in key.split("."):
        d = d[part]
    return d


def _set(d: dict, key: str, value) -> None:
    *head, last = key.split(".")
    for part in head:
        d = d.setdefault(part, {})
    d[last] = value


def _field_type(key: str):
    from conquer.config.experiment import Config

    cls = Config
    for part in key.split("."):
        hints = typing.get_type_hints(cls)
        cls = hints[part]
    return cls


def flips_of(key: str, base: dict) -> list[dict]:
    """The overrides that move ``key`` off its base value: each other choice, or one other value."""
    if key in FLIPS:
        return FLIPS[key]
    value = _get(base, key)
    kind = _field_type(key)
    if typing.get_origin(kind) is typing.Literal:
        return [{key: v} for v in typing.get_args(kind) if v != value]
    if isinstance(value, bool):
        return [{key: not value}]
    if isinstance(value, (int, float)):
        return [{key: value * 2 if value else type(value)(1 if isinstance(value, int) else 0.5)}]
    raise AssertionError(f"{key}: no flip known for {value!r}; add one to FLIPS")


def base_dict() -> dict:
    cfg = load_config(REPO / "configs" / "conquer_wod.toml").to_dict()
    for section, values in SHRINK.items():
        def merge(into, new):
            for k, v in new.items():
                merge(into[k], v) if isinstance(v, dict) else into.__setitem__(k, v)
        merge(cfg[section], values)
    return cfg


def build(overrides: dict):
    d = base_dict()
    for k, v in overrides.items():
        _set(d, k, v)
    return config_from_dict(d)


# -- the outputs ---------------------------------------------------------------------------------
class Context:
    def __init__(self, tiny_cache, tiny_segments):
        from conquer.data.cache import CacheSplit

        self.voxel, self.train_dir = tiny_cache("train")
        self.segment = tiny_segments[0]
        split = CacheSplit(self.train_dir, expect=self.voxel.voxel)
        self.frames = [split.read_frame(i, points=True, voxels=False) for i in range(len(split.frame_ids))]
        self.pair = (0, 1)


def _cheap(cfg, ctx: Context) -> dict:
    from conquer.data.dataset import CacheDataset
    from conquer.data.gt_database import object_rows
    from conquer.data.voxelize import voxelize
    from conquer.inference import keep_mask
    from conquer.train.optim import amp_enabled
    from conquer.train.run_span import RunSpan
    from conquer.train.sampler import steps_per_epoch
    from conquer.wod.frame import decode_frame
    from conquer.wod.tfrecord import read_records

    f = ctx.frames[0]
    vox = voxelize(f.points, cfg.voxel, np.random.default_rng(0))
    _, record = next(read_records(ctx.segment))
    train_set = CacheDataset(ctx.train_dir, ctx.voxel.voxel, cfg.model.max_voxels_train, shuffle_voxels=True, seed=0,
                             augment=cfg.train.augment, cap_rule=cfg.model.voxel_cap_rule)
    train = [train_set[(i, 0, 0, True)] for i in range(len(ctx.frames))]  # in turn: queues move on
    paste = _paste(cfg, ctx) if cfg.train.augment.gt_aug else None
    evals = CacheDataset(ctx.train_dir, ctx.voxel.voxel, cfg.model.max_voxels_eval,
                         cap_rule=cfg.model.voxel_cap_rule)[0]
    frame = {"frame_id": f.frame_id, "points": f.points, "gt_boxes": f.labels["boxes"], "gt_label": f.labels["label"],
             "gt_id": np.arange(len(f.labels["boxes"])), "gt_difficulty": f.labels["difficulty"]}
    rows = object_rows(frame, cfg.prepare, frame_index=1)
    # Two frames: one with more pairs above the floor than the top N, one with fewer (each rule then
    # keeps something the other does not).
    scores = [torch.from_numpy(np.random.default_rng(0).random(2000, dtype=np.float32) * top) for top in (0.2, 0.11)]
    held = cfg.predict.held(cfg.predict.top_n, cfg.predict.score_floor)
    spe = steps_per_epoch(100, cfg.train.batch_size)
    span = RunSpan(cfg.train.epochs * spe, spe, cfg.train.augment.gt_aug_fade_epochs)
    return {
        "voxels": (vox.coords, vox.features),
        "frame": decode_frame(record, returns=cfg.voxel.returns).points,
        "train_sample": [(t.voxel_coords, t.voxel_features, t.boxes) for t in train],
        "gt_aug_paste": paste,
        "eval_sample": (evals.voxel_coords, evals.voxel_features),
        "gt_database": (rows.column("label").to_numpy(), rows.column("num_points").to_numpy()),
        "predict": [keep_mask(s, *held).numpy() for s in scores],
        "optim": _optim_steps(cfg),
        "schedule": (span.total_steps, [span.gt_aug_steps(e, 0) for e in range(cfg.train.epochs)]),
        "amp": amp_enabled(cfg.train.amp, torch.device("cuda")),
        "matching": _matching(cfg),
    }


def _matching(cfg) -> tuple:
    """The Hungarian matching of 60 queries near 12 GTs (noisy copies of their codes) under the config's costs."""
    from conquer.losses.matcher import HungarianMatcher
    from conquer.ops.box_coder import BoxCoder

    g = torch.Generator().manual_seed(0)
    coder = BoxCoder(cfg.voxel.point_cloud_range, cfg.model.z_code_range)
    boxes = torch.cat([torch.rand(12, 2, generator=g, dtype=torch.float64) * 16 - 8,
                       torch.rand(12, 1, generator=g, dtype=torch.float64),
                       torch.rand(12, 3, generator=g, dtype=torch.float64) * 3 + 0.5,
                       torch.rand(12, 1, generator=g, dtype=torch.float64) * 6.2 - 3.1], dim=1)
    target = {"labels": torch.randint(0, 3, (12,), generator=g), "boxes": boxes, "codes": coder.encode(boxes)}
    codes = target["codes"][torch.randint(0, 12, (60,), generator=g)] + 0.05 * torch.randn(60, 8, generator=g,
                                                                                           dtype=torch.float64)
    codes[:, :6] = codes[:, :6].clamp(0.01, 0.99)
    logits = torch.randn(1, 60, 3, generator=g, dtype=torch.float64)
    (rows, cols), = HungarianMatcher(cfg.model.matcher, cfg.model.loss, coder)(logits, codes[None], [target])
    return rows, cols


def _paste(cfg, ctx: Context) -> tuple:
    """GT-Aug's paste into the first frame with a dense grid of scene points added (the tiny
    scenes have none where objects get pasted): the points and boxes after it."""
    from conquer.data.augment import GTSampler

    f = ctx.frames[0]
    g = np.stack(np.meshgrid(np.arange(-30, 30, 0.5), np.arange(-30, 30, 0.5), np.arange(-1.0, 3.0, 0.5)), -1)
    grid = np.concatenate([g.reshape(-1, 3), np.zeros((g.size // 3, 2))], 1).astype(f.points.dtype)
    lab = f.labels
    points, boxes, _, _ = GTSampler(ctx.train_dir, cfg.train.augment).sample(
        f.frame_id, np.concatenate([f.points, grid]), lab["boxes"].astype(np.float32), lab["label"].astype(np.int64),
        np.random.default_rng(0))
    return points, boxes


def _optim_steps(cfg) -> tuple:
    """Three optimiser steps on a small module with fixed, large gradients: lrs, momenta, weights."""
    from conquer.train.optim import build_optimizer, build_scheduler, clip_gradients

    torch.manual_seed(0)
    module = torch.nn.ModuleDict({"sampling_offsets": torch.nn.Linear(4, 4), "other": torch.nn.Linear(4, 4)})
    opt = build_optimizer(module, cfg.train.optim)
    sched = build_scheduler(opt, cfg.train.optim, total_steps=10)
    out = []
    for step in range(3):
        for i, p in enumerate(module.parameters()):
            p.grad = torch.full_like(p, 5.0 * (i + 1) * (step + 1) * 1e-4 if step == 1 else 5.0 * (i + 1))
        clip_gradients(module, cfg.train.optim)
        opt.step()
        sched.step()
        out.append([(g["lr"], g["betas"]) for g in opt.param_groups])
    return out, [p.detach().clone() for p in module.parameters()]


def _model_outputs(cfg, ctx: Context) -> dict:
    """One seeded forward + backward on the two-frame batch: total loss and parts, gradient
    norms per module, BN running means, and the EMA decoder after one update."""
    from conquer.classes import type_to_index
    from conquer.data.dataset import Sample, collate, select_targets
    from conquer.data.voxelize import voxelize
    from conquer.losses.criterion import build_criterion
    from conquer.models.detector import ConQueR

    torch.manual_seed(0)
    model = ConQueR(cfg)
    with torch.no_grad():
        # As after some training: the heads' zero-initialised box layers moved (so the decoder
        # layers' boxes and matches differ), the EMA decoder apart from the online one.
        for p in model.decoder.heads.parameters():
            p.add_(torch.randn_like(p) * 0.05)
        for p in (model.ema_decoder.parameters() if model.ema_decoder is not None else ()):
            p.add_(torch.randn_like(p) * 0.05)
    samples = []
    for n, i in enumerate(ctx.pair):
        f = ctx.frames[i]
        vox = voxelize(f.points, cfg.voxel, np.random.default_rng(i))
        lab = f.labels
        keep = np.flatnonzero(select_targets(lab["boxes"], lab["label"], lab["num_points"], cfg.voxel))
        keep = keep[: len(keep) - n]  # the second frame one GT fewer: the batch has padding slots
        samples.append(Sample(f.frame_id, vox.coords, vox.features, lab["boxes"][keep].astype(np.float32),
                              type_to_index(lab["label"][keep])))
    batch = collate(samples, model.coder)
    model.train()
    out = model(batch)
    local = sum(len(t["labels"]) for t in batch["targets"])
    result = build_criterion(cfg.model, model.coder)(out, batch["targets"], 2.0 * local)  # as on 2 ranks
    loss, parts = result.total, result.terms
    loss.backward()
    grads = {name: sum(float(p.grad.abs().sum()) for p in m.parameters() if p.grad is not None)
             for name, m in model.named_children()}
    bn = [m.running_mean.clone() for m in model.backbone.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    ema = None
    if model.ema_decoder is not None:
        model.update_ema()
        ema = [p.detach().clone() for p in model.ema_decoder.parameters()]
    return {"loss": (float(loss), {k: float(v) for k, v in parts.items()}, grads), "bn": bn, "ema": ema}


def _equal(a, b) -> bool:
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape and \
            bool(torch.equal(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.shape(a) == np.shape(b) and bool(np.array_equal(a, b))
    return a == b


@pytest.fixture(scope="module")
def context(tiny_cache, tiny_segments):
    return Context(tiny_cache, tiny_segments)


@lru_cache(maxsize=1)
def _base_model(ctx_id: int, ctx: Context) -> dict:
    return _model_outputs(build({}), ctx)


KEYS = sorted(table_keys())


def test_the_outputs_are_deterministic(context):
    """The control: the base outputs computed twice are equal, so a difference below is the key's."""
    cfg = build({})
    assert all(_equal(a, b) for a, b in zip(_cheap(cfg, context).values(), _cheap(cfg, context).values()))
    assert _equal(_model_outputs(cfg, context), _model_outputs(cfg, context))


@pytest.mark.parametrize("key", KEYS)
def test_every_fidelity_key_is_live(key, context):
    base_cfg = build({})
    base = _cheap(base_cfg, context)
    model_key = key.startswith(("model.", "voxel."))
    if model_key:
        base.update(_base_model(id(context), context))
    target = target_of(key)
    for overrides in flips_of(key, base_cfg.to_dict()):
        cfg = build(overrides)
        got = _cheap(cfg, context)
        if model_key:
            got.update(_model_outputs(cfg, context))
        assert not _equal(got[target], base[target]), f"{overrides}: {target} unchanged (a switch that does nothing)"
        # The matching compares the losses' vectors (model.loss) in the voxel range's coding.
        may_change = {target} | (set(MODEL_OUTPUTS) | {"voxels", "matching"} if model_key else set())
        if key.startswith("train.augment.") and target != "schedule":
            may_change |= {"train_sample", "gt_aug_paste"}
        if key == "model.voxel_cap_rule":
            may_change.add("eval_sample")
        moved = [name for name in CHEAP if name not in may_change and not _equal(got[name], base[name])]
        assert not moved, f"{overrides}: also changed {moved}"


def test_every_table_key_has_a_flip():
    """Each key the table names resolves to a target and at least one flip (none silently skipped)."""
    base = build({}).to_dict()
    assert len(KEYS) == 110
    for key in KEYS:
        assert target_of(key)
        assert flips_of(key, base)
    assert dataclasses.is_dataclass(build({}))
