"""Query Contrast's embeddings (ConQueR): the shared MLP ``h`` and the projector ``g``.

The two sides come from the decoder, through :mod:`conquer.models.outputs`: the online
queries' head outputs of every decoder layer, and the EMA decoder's outputs of the noised
GT groups (:func:`conquer.models.ema_decoder.embed_groups`). Per layer, the
features a layer choice names (``last_ffn``: class logits + refined box codes, or + the
raw box deltas; ``last_decoder``: the layer's output state; ``second_last_ffn``: the heads'
second-to-last activations) -> ``h`` (GTs and queries alike) -> ``g`` (queries only, or both,
or neither). The InfoNCE loss on them is in :mod:`conquer.losses.query_contrast`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from conquer.config import QueryContrastConfig
from conquer.models.gt_groups import GTGroups
from conquer.models.outputs import HeadOutput, QueryContrastOutput
from conquer.models.transformer import MLP
from conquer.ops.box_coder import CODE_SIZE


def embed_dim_in(cfg: QueryContrastConfig, d_model: int, num_classes: int, box_width: int = CODE_SIZE) -> int:
    """Width of the features the contrast embeds, for its layer choice (``box_width``: the box part's, 8 or 7)."""
    return {"last_ffn": num_classes + box_width, "last_decoder": d_model, "second_last_ffn": 2 * d_model}[cfg.layer]


class QueryContrast(nn.Module):
    """The embedding MLPs ``h`` and ``g``, and which GT groups are the contrast's positives."""

    def __init__(self, cfg: QueryContrastConfig, d_model: int, num_classes: int, box_width: int = CODE_SIZE):
        super().__init__()
        self.cfg = cfg
        dim = cfg.embed_dim or d_model
        # Only what the loss uses gets built (DDP wants every parameter in every step's graph):
        # the GIoU similarity compares boxes, not embeddings.
        self.h = MLP(embed_dim_in(cfg, d_model, num_classes, box_width), dim, dim, 2) if cfg.uses_embeddings else None
        self.g = MLP(dim, dim, dim, 2) if cfg.uses_embeddings and cfg.projection != "none" else None

    def features(self, out: HeadOutput) -> Tensor:
        """The features one layer's outputs contribute, [B, N, D]."""
        if self.cfg.layer == "last_decoder":
            if out.hidden is None:
                raise ValueError("model.query_contrast.layer = 'last_decoder' needs the decoder layer's state (hidden)")
            return out.hidden
        if self.cfg.layer == "second_last_ffn":
            return out.penult
        if self.cfg.embed_input == "delta":
            return torch.cat([out.logits, out.box_mlp_out], dim=-1)
        return out.embed

    def contrast_groups(self, groups: GTGroups) -> list[int]:
        """Groups whose EMA embeddings are positives: the noised ones (multi-positive) and the
        original GTs where :func:`~conquer.models.gt_groups.make_groups` added them (included,
        or the only positives); never the denoising negatives."""
        return [j for j, (noised, neg) in enumerate(zip(groups.noised, groups.negative))
                if not neg and (not noised or self.cfg.multi_positive)]

    def embed_queries(self, x: Tensor) -> Tensor:
        if self.h is None:
            return x
        e = self.h(x)
        return self.g(e) if self.g is not None else e

    def embed_gts(self, x: Tensor) -> Tensor:
        if self.h is None:
            return x
        e = self.h(x)
        return self.g(e) if self.g is not None and self.cfg.projection == "both" else e

    def unused_term(self) -> Tensor | float:
        """0 x the embedding MLPs' parameters: keeps them in the graph of a batch without GTs
        (no groups), so DDP ranks agree on which parameters get gradients."""
        params = [p for m in (self.h, self.g) if m is not None for p in m.parameters()]
        return sum(p.sum() for p in params) * 0.0 if params else 0.0

    def forward(self, queries: list[HeadOutput], ema: list[HeadOutput], groups: list[int]) -> QueryContrastOutput:
        """Both sides' embeddings per decoder layer: the online ``queries``' outputs and the
        EMA decoder's outputs of the GT ``groups``."""
        return QueryContrastOutput(
            groups=groups,
            query_embed=[self.embed_queries(self.features(h)) for h in queries],
            gt_embed=[self.embed_gts(self.features(e)) for e in ema],
            ema_codes=[e.codes for e in ema],
        )

