"""Batches on the training device, and the model's outputs back in float32 for the losses."""

from __future__ import annotations

import dataclasses

import torch


def to_device(batch: dict, device: torch.device) -> dict:
    """The tensors of a collated batch (voxels, targets) moved to ``device``."""
    out = dict(batch)
    out["voxel_coords"] = batch["voxel_coords"].to(device, non_blocking=True)
    out["voxel_features"] = batch["voxel_features"].to(device, non_blocking=True)
    out["targets"] = [{k: v.to(device) for k, v in t.items()} for t in batch["targets"]]
    return out


def float32_outputs(outputs):
    """AMP outputs (a :class:`~conquer.models.outputs.ModelOutput`, its fields' dataclasses, dicts,
    lists) back to float32 for the losses (matching and GIoU are precision-sensitive)."""
    def conv(x):
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            return x.float()
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return dataclasses.replace(x, **{f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)
                                             if f.init})
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return type(x)(conv(v) for v in x)
        return x
    return conv(outputs)
