"""The direction head's place in the detector: which head a config builds, and its reading of
the predicted boxes (and, in training, of the GT boxes) after the decoder."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conquer.config import Config
from conquer.models.direction_head import BoxEndsDirection
from conquer.models.direction_points import BoxPointsHeading, frame_voxels
from conquer.models.outputs import GTDirection, GTHeading, ModelOutput
from conquer.ops.box_coder import CODE_SIZE, code_heading, heading_bin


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


def read_directions(model: nn.Module, out: ModelOutput, fmap: Tensor, batch: dict) -> None:
    """The direction head's reading of every decoder layer's boxes (replacing the box MLP's
    slot 7, which the encoder's proposals then do not train either) and, in training, of
    the GT boxes. "ends": turn logits, ``direction`` [B, Q] and ``direction_gt``. "points": the
    last layer's ``heading_scores`` [B, Q, J] of candidate headings (the earlier layers' boxes
    are never output), and ``heading_gt`` of the GT boxes shown at random headings."""
    points = isinstance(model.direction_head, BoxPointsHeading)
    if points:
        voxels, valid_voxels = frame_voxels(batch, model.input_proj[0].weight.dtype)

        def read(codes: Tensor, classes: Tensor) -> Tensor:
            return model.direction_head(voxels, valid_voxels, model.coder.decode(codes), classes)
    else:
        fmap = model.direction_head.project(fmap)

        def read(codes: Tensor, classes: Tensor) -> Tensor:
            return model.direction_head(fmap, model.coder.bev_reference(codes))
    out.enc = out.enc.without_direction()
    out.heads = [h.without_direction() for h in out.heads]
    for h in (out.heads[-1:] if points else out.heads):  # "points": the last layer's boxes only
        reading = read(h.codes.detach(), h.logits.detach().sigmoid())
        if points:
            h.heading_scores = reading
        else:
            h.direction = reading
    targets = batch.get("targets")
    if not model.training or targets is None:
        return
    m = max((len(t["labels"]) for t in targets), default=0)
    codes = fmap.new_zeros(len(targets), max(m, 1), CODE_SIZE)
    codes[..., 3:6], codes[..., 7] = 0.01, 1.0  # padding: a small box, never in a loss
    valid = torch.zeros(codes.shape[:2], dtype=torch.bool, device=fmap.device)
    classes = codes.new_zeros(*codes.shape[:2], model.num_classes)
    for i, t in enumerate(targets):  # B samples: their GTs into the padded block
        n = len(t["labels"])
        codes[i, :n] = t["codes"].to(codes)
        valid[i, :n] = True
        classes[i, :n] = F.one_hot(t["labels"].to(classes.device), model.num_classes).to(classes)
    if not points:
        out.direction_gt = GTDirection(read(codes, classes), valid)
        return
    # Each GT box shown at a random heading: the head must find its own.
    true = code_heading(codes)
    shown = true + (torch.rand(codes.shape[:2], device=codes.device, dtype=codes.dtype) * 2 - 1) * math.pi
    codes = torch.cat([codes[..., :6], shown.sin()[..., None], shown.cos()[..., None]], dim=-1)
    scores = read(codes, classes)
    out.heading_gt = GTHeading(scores, heading_bin(shown, true, scores.shape[-1]), valid)
