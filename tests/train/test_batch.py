"""The model's AMP outputs reach the losses in float32, the typed contract's dataclasses included."""

from __future__ import annotations

import torch

from conquer.models.outputs import DenoisingOutput, ModelOutput
from conquer.train.batch import float32_outputs
from tests.support.outputs import head


def test_every_float_tensor_of_a_model_output_comes_back_in_float32():
    half = head(torch.zeros(1, 4, 3, dtype=torch.float16), torch.zeros(1, 4, 8, dtype=torch.float16))
    index = torch.zeros(1, 4, dtype=torch.long)
    out = ModelOutput(heads=[half, half], enc=half, query_index=index, denoising=DenoisingOutput([half], [False]))
    got = float32_outputs(out)
    tensors = [got.enc.logits, got.enc.embed, *[h.codes for h in got.heads], got.denoising.layers[0].logits]
    assert all(t.dtype == torch.float32 for t in tensors)
    assert got.query_index.dtype == torch.long and got.denoising.negative == [False]
    assert out.heads[0].logits.dtype == torch.float16  # the model's own outputs are left as they were
