"""The EMA decoder (ConQueR): an exponential-moving-average copy of the online
:class:`~conquer.models.decoder.Decoder` (no gradients), which embeds the noised GT groups for
the Query Contrast."""

from __future__ import annotations

import copy
from dataclasses import replace

import torch
from torch import Tensor

from conquer.models.decoder import Decoder
from conquer.models.gt_groups import GTGroups, group_attention_mask
from conquer.models.outputs import HeadOutput


def ema_copy(decoder: Decoder) -> Decoder:
    """A frozen copy of ``decoder`` (the EMA decoder at the start)."""
    ema = copy.deepcopy(decoder)
    for p in ema.parameters():
        p.requires_grad_(False)
    return ema


@torch.no_grad()
def ema_update(ema: Decoder, online: Decoder, momentum: float) -> None:
    """``ema = momentum * ema + (1 - momentum) * online`` (momentum 0: a copy); buffers copied."""
    params = list(ema.parameters())
    torch._foreach_mul_(params, momentum)
    torch._foreach_add_(params, [p.detach() for p in online.parameters()], alpha=1.0 - momentum)
    for e, o in zip(ema.buffers(), online.buffers()):
        e.copy_(o)


@torch.no_grad()
def embed_groups(ema: Decoder, online: Decoder, memory: Tensor, groups: GTGroups, which: list[int],
                 gt_head: str) -> list[HeadOutput]:
    """The EMA decoder's outputs for the GT groups ``which`` (each group seeing only itself),
    per layer, rows [B, len(which) * M]. ``gt_head = "online"`` (the released code's GT
    side): the ``online`` decoder's heads, without gradient, on the EMA hidden states, each
    refining the box its EMA layer started from (the EMA heads' boxes between layers);
    ``"ema"``: the EMA heads' own outputs."""
    codes, cls = groups.select(which)
    mask = group_attention_mask(0, len(which), groups.num_slots, memory.device)
    outs = ema(memory.detach(), codes, cls, mask=mask)
    if gt_head == "online":
        refs = [codes] + [e.codes for e in outs[:-1]]
        outs = [replace(head(e.hidden, r), hidden=e.hidden) for head, e, r in zip(online.heads, outs, refs)]
    return outs
