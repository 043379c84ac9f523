"""The weight of every loss term, by where the term comes from, built once from the config
(DETR's ``weight_dict``, with the auxiliary heads' keys spelt out).

Keys: ``enc/<term>`` (the encoder's proposals), ``dec<i>/<term>`` (decoder layer i),
``dn<i>/<term>`` (the denoising groups at layer i), ``qc<i>`` (Query Contrast at layer i),
``gt/direction`` (the direction head on the GT boxes); ``<term>`` is one of ``cls``,
``bbox``, ``giou``, ``heading``, ``direction``. A term without a weight is an error naming it,
so a new term cannot enter the total unweighted, nor be left out of it silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from conquer.config import ModelConfig


class MissingWeightError(KeyError):
    """A loss term has no weight in the table (a new term needs one where the table is built)."""


@dataclass(frozen=True)
class WeightTable:
    """Loss-term key -> weight (see the module docstring)."""

    weights: dict[str, float]

    @staticmethod
    def from_config(model: ModelConfig) -> WeightTable:
        """Every term a model of this config can produce, with its weight from ``model.loss``,
        ``model.denoising`` and ``model.query_contrast``."""
        layers = model.transformer.decoder_layers
        head = model.loss.weights()
        heads = ("enc", *(f"dec{i}" for i in range(layers)))
        table = {f"{name}/{term}": w for name in heads for term, w in head.items()}
        table["gt/direction"] = model.loss.direction_gt_weight
        dn = model.denoising.weights()
        table.update({f"dn{i}/{term}": w for i in range(layers) for term, w in dn.items()})
        table.update({f"qc{i}": model.query_contrast.weight for i in range(layers)})
        return WeightTable(table)

    def weight(self, key: str) -> float:
        """The weight of term ``key``."""
        try:
            return self.weights[key]
        except KeyError:
            raise MissingWeightError(f"loss term {key!r} has no weight: add it to WeightTable.from_config") from None

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """The weighted sum of ``terms`` in one fixed order, so the same terms always give the same
        bits: each head's weighted terms summed first, the denoising's layers summed into one
        summand (the denoising loss), then the summands in the order they come."""
        summands: dict[str, dict[str, list[torch.Tensor]]] = {}
        for key, value in terms.items():
            head = key.split("/")[0]
            summand = "dn" if head.startswith("dn") else head
            summands.setdefault(summand, {}).setdefault(head, []).append(self.weight(key) * value)
        return sum(sum(sum(parts) for parts in heads.values()) for heads in summands.values())
