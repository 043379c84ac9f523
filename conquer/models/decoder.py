"""The decoder: BoxAttention decoder layers with iterative box refinement, one box MLP (the
box embedding) and one prediction head per layer, as one module (the EMA decoder is a copy).

Before each layer the previous boxes and class part (the proposals' agnostic score copied to
every class for the first layer, then the previous layer's sigmoid probabilities) go through
that layer's 3-layer box MLP: a positional term on the attention queries / keys (released
code) or added into the query features (``box_embedding = "residual"``). The boxes that steer
the next layer (its attention and box MLP) are detached; with ``look_forward_twice``
(released code, DINO) each layer's prediction refines the previous layer's box with its
gradient, so a layer's loss also trains the layer before.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from conquer.config import ModelConfig
from conquer.models.box_refinement import box_input
from conquer.models.outputs import HeadOutput
from conquer.models.prediction_head import PredictionHead
from conquer.models.transformer import MLP, DecoderLayer
from conquer.ops.box_coder import CODE_SIZE, BoxCoder


class Decoder(nn.Module):
    """``layers`` (decoder layers), ``box_embed`` (their box MLPs) and ``heads`` (their prediction heads)."""

    def __init__(self, m: ModelConfig, coder: BoxCoder):
        super().__init__()
        t = m.transformer
        self.coder = coder
        self.sigmoid_heading = t.heading_code == "sigmoid"
        self.positional = t.box_embedding == "positional"
        self.look_forward_twice = t.look_forward_twice
        box_width = CODE_SIZE - 1 if self.sigmoid_heading else CODE_SIZE  # what box_input gives
        self.layers = nn.ModuleList(
            DecoderLayer(t.d_model, t.num_heads, t.ffn_dim, t.dropout, t.box_points, t.box_attention_init,
                         t.box_attention_size)
            for _ in range(t.decoder_layers)
        )
        self.box_embed = nn.ModuleList(MLP(m.num_classes + box_width, t.d_model, t.d_model, 3)
                                       for _ in range(t.decoder_layers))
        self.heads = nn.ModuleList(PredictionHead(t.d_model, m.num_classes, self.sigmoid_heading)
                                   for _ in range(t.decoder_layers))

    def forward(self, memory: Tensor, ref: Tensor, cls_part: Tensor, tgt: Tensor | None = None,
                mask: Tensor | None = None) -> list[HeadOutput]:
        """Every layer's predictions, rows as the inputs'.

        Args:
            memory: [B, C, H, W] encoder memory.
            ref: [B, N, 8] initial box codes (detached).
            cls_part: [B, N, K] class part of the first layer's box embedding input.
            tgt: [B, N, C] initial content (zeros by default).
            mask: [N, N] self-attention mask (True = may not attend).

        Returns:
            one :class:`HeadOutput` per layer, ``hidden`` the layer's output state.
        """
        if tgt is None:
            tgt = ref.new_zeros(*ref.shape[:2], memory.shape[1])
        prev = ref  # the box this layer's prediction refines (with its gradient: look forward twice)
        outs = []
        for i, (layer, box_mlp, head) in enumerate(zip(self.layers, self.box_embed, self.heads)):
            emb = box_mlp(torch.cat([cls_part, box_input(ref, self.sigmoid_heading)], dim=-1))
            if self.positional and i > 0:
                # Released code: a positional term on q / k and the cross-attention query.
                tgt = layer(tgt, memory, self.coder.bev_reference(ref), mask, pos=emb)
            else:
                # "residual": added into the content before every layer. The first layer of
                # "positional" too: the content is still empty there, and the released code
                # makes the embedding the content (value and residual) of its first layer.
                tgt = layer(tgt + emb, memory, self.coder.bev_reference(ref), mask)
            out = head(tgt, prev if self.look_forward_twice else ref)
            out.hidden = tgt
            outs.append(out)
            prev = out.codes
            ref = prev.detach()
            cls_part = out.logits.sigmoid().detach()
        return outs
