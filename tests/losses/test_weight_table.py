"""The loss's one weight table: every term a config can produce has a weight by where it comes
from, the total is the weighted sum, and a term without a weight is refused by name."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from conquer.config import ModelConfig
from conquer.config.conquer_parts import DenoisingConfig, QueryContrastConfig
from conquer.losses.weight_table import MissingWeightError, WeightTable


def test_the_table_names_each_term_by_its_source():
    model = ModelConfig(denoising=DenoisingConfig(enabled=True, bbox_weight=0.5),
                        query_contrast=QueryContrastConfig(enabled=True, weight=0.3))
    model = dataclasses.replace(model, loss=dataclasses.replace(model.loss, giou_weight=2.5, direction_gt_weight=0.7))
    w = WeightTable.from_config(model).weights
    layers = model.transformer.decoder_layers
    assert w["enc/giou"] == w["dec0/giou"] == w[f"dec{layers - 1}/giou"] == 2.5
    assert w["dn1/bbox"] == 0.5 and w["dec1/bbox"] == model.loss.bbox_weight
    assert w["qc2"] == 0.3 and w["gt/direction"] == 0.7 and w["dec0/direction"] == model.loss.direction_weight
    assert f"dec{layers}/cls" not in w


def test_total_is_the_weighted_sum_and_an_unweighted_term_is_refused():
    table = WeightTable.from_config(ModelConfig(query_contrast=QueryContrastConfig(enabled=True, weight=0.5)))
    terms = {"enc/cls": torch.tensor(1.0), "dec0/bbox": torch.tensor(2.0), "dn0/giou": torch.tensor(3.0),
             "qc1": torch.tensor(4.0)}
    assert table.total(terms).item() == pytest.approx(1.0 * 1 + 4.0 * 2 + 1.0 * 3 + 0.5 * 4)
    with pytest.raises(MissingWeightError, match="'dec0/novel'"):
        table.total({**terms, "dec0/novel": torch.tensor(1.0)})
