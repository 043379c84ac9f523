"""The EMA decoder: an exponential-moving-average copy of the decoder layers, box MLPs and
prediction heads (no gradients), which embeds the noised GT groups for the Query Contrast."""

from __future__ import annotations

import copy
from dataclasses import replace

import torch
from torch import Tensor, nn

from conquer.models.gt_groups import GTGroups, group_attention_mask
from conquer.models.outputs import HeadOutput


class EMADecoder(nn.Module):
    """An exponential-moving-average copy of the decoder layers, box MLPs and prediction heads."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.decoder_layers = copy.deepcopy(model.decoder_layers)
        self.query_pos = copy.deepcopy(model.query_pos)
        self.heads = copy.deepcopy(model.heads)
        for p in self.parameters():
            p.requires_grad_(False)

    @staticmethod
    def _parts(stack: nn.Module) -> list[nn.Module]:
        """The decoder layers, box MLPs and heads of ``stack`` (the online model, or this copy)."""
        return [stack.decoder_layers, stack.query_pos, stack.heads]

    @torch.no_grad()
    def update(self, model: nn.Module, momentum: float) -> None:
        """``ema = momentum * ema + (1 - momentum) * online`` (momentum 0: a copy)."""
        mine = self._parts(self)
        ema = [p for m in mine for p in m.parameters()]
        online = [p.detach() for m in self._parts(model) for p in m.parameters()]
        torch._foreach_mul_(ema, momentum)
        torch._foreach_add_(ema, online, alpha=1.0 - momentum)
        for e, o in zip((b for m in mine for b in m.buffers()), (b for m in self._parts(model) for b in m.buffers())):
            e.copy_(o)

    @torch.no_grad()
    def embed_groups(self, model: nn.Module, memory: Tensor, groups: GTGroups, which: list[int],
                     gt_head: str) -> list[HeadOutput]:
        """The EMA decoder's outputs for the GT groups ``which`` (each group seeing only itself),
        per layer, rows [B, len(which) * M]. ``gt_head = "online"`` (the released code's GT
        side): the online heads, without gradient, on the EMA hidden states, each refining the
        box its EMA layer started from (the EMA heads' boxes between layers); ``"ema"``: the
        EMA heads' own outputs."""
        codes, cls = groups.select(which)
        mask = group_attention_mask(0, len(which), groups.num_slots, memory.device)
        ema = model.decode(memory.detach(), codes, cls, stack=self, mask=mask)
        if gt_head == "online":
            refs = [codes] + [e.codes for e in ema[:-1]]
            ema = [replace(head(e.hidden, r), hidden=e.hidden) for head, e, r in zip(model.heads, ema, refs)]
        return ema
