"""AdamW with per-parameter-group learning rates, and the OneCycle schedule.

The released code cycles Adam's beta1 between 0.95 and 0.85 against the learning rate and
asks for a 0.1x learning rate on the BoxAttention box projections, which its single-max_lr
``OneCycleLR`` then overrides (see ``OptimConfig.offset_lr_mult``); torch's ``OneCycleLR``
here gets one max lr per group, so a multiplier other than 1 takes effect.

Each group keeps its peak in ``peak_lr``: ``OneCycleLR`` overwrites ``lr`` with its
starting value, so a schedule rebuilt later (a time budget re-planning the step count)
must not read ``lr`` as the peak.
"""

from __future__ import annotations

import torch
from torch import nn

from conquer.config import OptimConfig
from conquer.models.box_attention import BoxAttention


def parameter_groups(model: nn.Module, cfg: OptimConfig) -> list[dict]:
    """Two groups: BoxAttention sampling offsets (``lr * offset_lr_mult``) and the rest."""
    offsets, rest = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (offsets if BoxAttention.offset_lr_key in name else rest).append(p)
    groups = [{"params": rest, "lr": cfg.lr, "peak_lr": cfg.lr, "name": "default"}]
    if offsets:
        lr = cfg.lr * cfg.offset_lr_mult
        groups.append({"params": offsets, "lr": lr, "peak_lr": lr, "name": "box_attention_offsets"})
    return groups


def peak_lr(group: dict) -> float:
    """A group's peak learning rate: ``peak_lr``, else (optimiser state saved before that
    key existed) OneCycle's own ``max_lr``, else ``lr`` (a group no schedule touched yet)."""
    for key in ("peak_lr", "max_lr", "lr"):
        if key in group:
            return float(group[key])
    raise KeyError("parameter group without a learning rate")


def build_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW over :func:`parameter_groups`."""
    return torch.optim.AdamW(parameter_groups(model, cfg), lr=cfg.lr, betas=tuple(cfg.betas),
                             weight_decay=cfg.weight_decay, eps=cfg.eps)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig,
                    total_steps: int) -> torch.optim.lr_scheduler.OneCycleLR:
    """OneCycle over ``total_steps`` optimiser steps; each group peaks at its :func:`peak_lr`."""
    lo, hi = cfg.momentum_range
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer,
        max_lr=[peak_lr(g) for g in optimizer.param_groups],
        total_steps=max(int(total_steps), 2),
        pct_start=cfg.pct_start,
        div_factor=cfg.div_factor,
        final_div_factor=cfg.final_div_factor,
        cycle_momentum=True,
        base_momentum=lo,
        max_momentum=hi,
        anneal_strategy="cos",
    )


def stretch_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig,
                      scheduler: torch.optim.lr_scheduler.OneCycleLR, done_steps: int, old_total: int,
                      new_total: int) -> torch.optim.lr_scheduler.OneCycleLR:
    """The rest of a OneCycle stretched from ``old_total`` to ``new_total`` steps at step
    ``done_steps``: a OneCycle of ``n`` steps advanced to the same fraction of the cycle as
    the old one had reached (so the learning rate goes on from where it was), with
    ``new_total - done_steps`` steps left. ``scheduler``'s position is where the old cycle
    stands (it may itself have been stretched before)."""
    reached = scheduler.last_epoch / max(scheduler.total_steps, 1)  # fraction of the cycle done
    left = max(new_total - done_steps, 1)
    n = max(round(left / max(1.0 - reached, 1e-9)), left + 1)
    return rebuild_scheduler(optimizer, cfg, n, n - left)


def rebuild_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int,
                      done_steps: int) -> torch.optim.lr_scheduler.OneCycleLR:
    """OneCycle over a new ``total_steps``, advanced past the ``done_steps`` already taken:
    the next optimiser step gets the lr (and beta1) the new schedule gives step ``done_steps``."""
    scheduler = build_scheduler(optimizer, cfg, total_steps)
    for _ in range(done_steps):
        scheduler.step()
    return scheduler


def clip_gradients(model: nn.Module, cfg: OptimConfig) -> None:
    """Clip the gradients' global norm at ``grad_clip`` (0 = no clipping, the released ConQueR)."""
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)


def amp_enabled(amp: bool, device: torch.device) -> bool:
    """Whether training autocasts to fp16: ``train.amp`` on a CUDA device (ignored on the CPU)."""
    return amp and device.type == "cuda"
