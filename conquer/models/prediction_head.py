"""The prediction head of one decoder layer (and, class-agnostic, of the encoder's proposals):
class logits and refined boxes from a query's state."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from conquer.models.box_refinement import box_input, refine
from conquer.models.outputs import HeadOutput
from conquer.models.transformer import MLP
from conquer.ops.box_coder import CODE_SIZE


class PredictionHead(nn.Module):
    """Class logits + box deltas of one decoder layer: two 3-layer MLPs (released code)."""

    def __init__(self, d_model: int, num_classes: int, sigmoid_heading: bool = False):
        super().__init__()
        self.sigmoid_heading = sigmoid_heading  # model.transformer.heading_code = "sigmoid"
        self.cls = MLP(d_model, d_model, num_classes, 3)
        self.box = MLP(d_model, d_model, CODE_SIZE, 3)
        nn.init.constant_(self.cls.layers[-1].bias, -math.log((1 - 0.01) / 0.01))  # prior 0.01 (RetinaNet)
        nn.init.zeros_(self.box.layers[-1].weight)
        nn.init.zeros_(self.box.layers[-1].bias)

    def forward(self, hidden: Tensor, ref: Tensor) -> HeadOutput:
        """Head outputs for ``hidden`` [..., C] and reference codes ``ref`` [..., 8].

        ``logits`` [..., K]; ``codes`` [..., 8] the refined boxes; ``box_mlp_out`` [..., 8] the box
        MLP's raw output (refinement deltas in slots 0-6, the direction logit in slot 7);
        ``direction`` [...] that logit: the box must turn by pi (trained with
        ``heading_regression = "axis"``); Query Contrast's layer choices: ``embed`` [..., K + 8]
        the prediction, logits and refined codes (as the released code's cat(outputs_class,
        outputs_coord)), ``penult`` [..., 2C] the MLPs' second-to-last activations.
        """
        cls_hidden, logits = self.cls.forward_with_hidden(hidden)
        box_hidden, delta = self.box.forward_with_hidden(hidden)
        codes = refine(ref, delta, self.sigmoid_heading)
        embed = torch.cat([logits, box_input(codes, self.sigmoid_heading)], dim=-1)
        return HeadOutput(logits=logits, codes=codes, box_mlp_out=delta, direction=delta[..., 7], embed=embed,
                          penult=torch.cat([cls_hidden, box_hidden], dim=-1))
