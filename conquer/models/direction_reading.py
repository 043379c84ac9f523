"""The direction head's place in the detector: which head a config builds, and its reading of
the predicted boxes (and, in training, of the GT boxes) after the decoder."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conquer.config import Config
from conquer.models.direction_head import BoxEndsDirection
from conquer.models.direction_points import BoxPointsHeading, frame_voxels
from conquer.models.outputs import GTDirection, GTHeading, HeadOutput, ModelOutput
from conquer.ops.box_coder import CODE_SIZE, BoxCoder, code_heading, heading_bin


def build_direction_head(cfg: Config, in_channels: int) -> nn.Module | None:
    """``model.direction.head``'s module ("mlp": none, the box MLP's slot); ``in_channels``: the
    map the "ends" head samples."""
    m, v = cfg.model, cfg.voxel
    d = m.direction
    if d.head == "ends":
        extent_x = v.point_cloud_range[3] - v.point_cloud_range[0]
        return BoxEndsDirection(in_channels, d.channels, d.points, d.hidden, d.min_half_length / extent_x)
    if d.head == "points":
        return BoxPointsHeading(m.num_classes, d.bins, d.neighbours, d.hidden)
    return None


@dataclass
class DirectionReading:
    """The direction head's outputs: ``turn`` per decoder layer [B, Q] turn logits ("ends"), or
    ``heading_scores`` [B, Q, J] the last layer's candidate-heading scores ("points"); in
    training ``gt`` its reading of the GT boxes."""

    turn: list[Tensor] | None = None
    heading_scores: Tensor | None = None
    gt: GTDirection | GTHeading | None = None

    def apply(self, out: ModelOutput) -> ModelOutput:
        """``out`` with this reading as its heads' direction: it replaces the box MLP's slot 7,
        which the encoder's proposals then do not train either."""
        heads = [h.without_direction() for h in out.heads]
        if self.turn is not None:
            heads = [replace(h, direction=t) for h, t in zip(heads, self.turn)]
        else:
            heads[-1] = replace(heads[-1], heading_scores=self.heading_scores)
        return replace(out, enc=out.enc.without_direction(), heads=heads,
                       direction_gt=self.gt if isinstance(self.gt, GTDirection) else None,
                       heading_gt=self.gt if isinstance(self.gt, GTHeading) else None)


def read_directions(head: nn.Module, coder: BoxCoder, heads: list[HeadOutput], fmap: Tensor, batch: dict,
                    num_classes: int, dtype: torch.dtype, training: bool) -> DirectionReading:
    """The direction ``head``'s reading of the decoder layers' boxes (``heads``) and, in
    training, of the GT boxes. "ends": turn logits of every layer's boxes, sampled on ``fmap``;
    "points": the last layer's candidate-heading scores (the earlier layers' boxes are never
    output) from the input voxels (as ``dtype``, the model's), and of the GT boxes shown at random headings."""
    points = isinstance(head, BoxPointsHeading)
    if points:
        voxels, valid_voxels = frame_voxels(batch, dtype)

        def read(codes: Tensor, classes: Tensor) -> Tensor:
            return head(voxels, valid_voxels, coder.decode(codes), classes)
    else:
        fmap = head.project(fmap)

        def read(codes: Tensor, classes: Tensor) -> Tensor:
            return head(fmap, coder.bev_reference(codes))
    readings = [read(h.codes.detach(), h.logits.detach().sigmoid()) for h in (heads[-1:] if points else heads)]
    reading = DirectionReading(heading_scores=readings[0]) if points else DirectionReading(turn=readings)
    targets = batch.get("targets")
    if training and targets is not None:
        reading.gt = _read_gts(read, targets, fmap, num_classes, points)
    return reading


def _read_gts(read, targets: list[dict], fmap: Tensor, num_classes: int, points: bool) -> GTDirection | GTHeading:
    """The head's reading of the GT boxes, padded across the batch."""
    m = max((len(t["labels"]) for t in targets), default=0)
    codes = fmap.new_zeros(len(targets), max(m, 1), CODE_SIZE)
    codes[..., 3:6], codes[..., 7] = 0.01, 1.0  # padding: a small box, never in a loss
    valid = torch.zeros(codes.shape[:2], dtype=torch.bool, device=fmap.device)
    classes = codes.new_zeros(*codes.shape[:2], num_classes)
    for i, t in enumerate(targets):  # B samples: their GTs into the padded block
        n = len(t["labels"])
        codes[i, :n] = t["codes"].to(codes)
        valid[i, :n] = True
        classes[i, :n] = F.one_hot(t["labels"].to(classes.device), num_classes).to(classes)
    if not points:
        return GTDirection(read(codes, classes), valid)
    # Each GT box shown at a random heading: the head must find its own.
    true = code_heading(codes)
    shown = true + (torch.rand(codes.shape[:2], device=codes.device, dtype=codes.dtype) * 2 - 1) * math.pi
    codes = torch.cat([codes[..., :6], shown.sin()[..., None], shown.cos()[..., None]], dim=-1)
    scores = read(codes, classes)
    return GTHeading(scores, heading_bin(shown, true, scores.shape[-1]), valid)
