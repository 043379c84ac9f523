"""Model outputs built by hand for loss tests: only what the losses read filled in."""

from __future__ import annotations

import torch

from conquer.models.outputs import HeadOutput


def head(logits: torch.Tensor, codes: torch.Tensor) -> HeadOutput:
    """A head's outputs with ``logits`` [B, N, K] and ``codes`` [B, N, 8]; the rest zeros."""
    z = torch.zeros(*codes.shape[:-1], 1, dtype=codes.dtype)
    return HeadOutput(logits=logits, codes=codes, box_mlp_out=torch.zeros_like(codes), embed=z, penult=z)
