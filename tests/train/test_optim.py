"""Optimiser groups, the OneCycle schedule, and precise BN."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from conquer.config import OptimConfig, load_config
from conquer.models.detector import ConQueR
from conquer.train.optim import build_optimizer, build_scheduler
from conquer.train.precise_bn import update_bn_stats

REPO = Path(__file__).resolve().parents[2]


def test_offsets_get_their_own_learning_rate():
    model = ConQueR(load_config(REPO / "configs" / "voxel_detr_tiny.toml"))
    cfg = OptimConfig(lr=1e-3, offset_lr_mult=0.1)
    opt = build_optimizer(model, cfg)
    groups = {g["name"]: g for g in opt.param_groups}
    offset_ids = {id(p) for n, p in model.named_parameters() if "sampling_offsets" in n}
    assert offset_ids and {id(p) for p in groups["box_attention_offsets"]["params"]} == offset_ids
    assert sum(len(g["params"]) for g in opt.param_groups) == len(list(model.parameters()))
    assert groups["box_attention_offsets"]["lr"] == pytest.approx(1e-4)


def test_one_cycle_peaks_and_ends_where_configured():
    p = nn.Parameter(torch.zeros(1))
    q = nn.Parameter(torch.zeros(1))
    cfg = OptimConfig(lr=1e-3, pct_start=0.4, div_factor=10, final_div_factor=1e4, momentum_range=(0.85, 0.95))
    opt = torch.optim.AdamW([{"params": [p], "lr": cfg.lr}, {"params": [q], "lr": cfg.lr * 0.1}], betas=cfg.betas)
    sched = build_scheduler(opt, cfg, 100)
    lrs, betas = [], []
    for _ in range(100):
        lrs.append([g["lr"] for g in opt.param_groups])
        betas.append(opt.param_groups[0]["betas"][0])
        opt.step()
        sched.step()
    lrs = torch.tensor(lrs)
    assert lrs[0, 0] == pytest.approx(1e-4)  # lr / div_factor
    assert int(lrs[:, 0].argmax()) == 39  # peak after pct_start of the steps
    assert lrs[:, 0].max() == pytest.approx(1e-3, rel=1e-3)
    assert lrs[:, 1].max() == pytest.approx(1e-4, rel=1e-3)  # the group keeps its multiplier
    assert lrs[-1, 0] < 1e-6
    assert betas[0] == pytest.approx(0.95) and min(betas) == pytest.approx(0.85, abs=1e-3)


def test_precise_bn_recomputes_running_statistics():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4, momentum=0.01))
    batches = [torch.randn(64, 3) * 3 + 1 for _ in range(4)]
    before = model[1].running_mean.clone()
    assert update_bn_stats(model.eval(), batches) == 4
    with torch.no_grad():
        feats = [model[0](b) for b in batches]
    expected_mean = torch.stack([f.mean(0) for f in feats]).mean(0)
    expected_var = torch.stack([f.var(0, unbiased=True) for f in feats]).mean(0)
    assert torch.allclose(model[1].running_mean, expected_mean, atol=1e-5)
    assert torch.allclose(model[1].running_var, expected_var, atol=1e-4)
    assert not torch.allclose(before, expected_mean)
    assert not model.training and model[1].momentum == 0.01
    # No batches: statistics untouched.
    mean = model[1].running_mean.clone()
    assert update_bn_stats(model, []) == 0
    assert torch.equal(model[1].running_mean, mean)


def test_adamw_eps_is_the_configs():
    model = nn.Linear(2, 2)
    assert build_optimizer(model, OptimConfig(eps=1e-9)).param_groups[0]["eps"] == 1e-9
    assert OptimConfig().eps == 1e-9  # the code's (torch's default is 1e-8)
