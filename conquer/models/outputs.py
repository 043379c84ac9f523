"""What the detector hands its losses: the contract between :mod:`conquer.models` and
:mod:`conquer.losses`, in one place.

A forward returns a :class:`ModelOutput`: the encoder's proposals and every decoder
layer's predictions (:class:`HeadOutput`), and in training what ConQueR adds (the noised GT
groups, the denoising groups' predictions, the Query Contrast's embeddings) and the direction
head's reading of the GT boxes. A loss asks for what it needs with :meth:`ModelOutput.require`,
so a field the model did not give is one error naming it, at the boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

from torch import Tensor

if TYPE_CHECKING:
    from conquer.models.gt_groups import GTGroups


class ModelOutputError(ValueError):
    """A loss needs a field the model's output does not have (a bug, or a config the model was not built for)."""


@dataclass
class HeadOutput:
    """One prediction head's outputs over ``N`` rows (queries, or BEV cells for the encoder)."""

    logits: Tensor  # [B, N, K] class logits
    codes: Tensor  # [B, N, 8] refined box codes
    box_mlp_out: Tensor  # [B, N, 8] the box MLP's raw output: refinement deltas 0-6, the direction logit 7
    embed: Tensor  # [B, N, K + 8] logits and refined codes (Query Contrast's "last_ffn" input)
    penult: Tensor  # [B, N, 2C] the MLPs' second-to-last activations
    hidden: Tensor | None = None  # [B, N, C] the decoder layer's output state (decoder layers only)
    direction: Tensor | None = None  # [B, N] turn-by-pi logit (heading_regression = "axis")
    heading_scores: Tensor | None = None  # [B, N, J] candidate-heading scores (the "points" direction head)

    def rows(self, part: slice) -> HeadOutput:
        """The same outputs for a slice of the rows (e.g. the queries before appended groups)."""
        return HeadOutput(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[:, part]
                             for f in fields(self)})

    def without_direction(self) -> HeadOutput:
        """These outputs with no direction reading (a direction head replaces the box MLP's)."""
        return replace(self, direction=None, heading_scores=None)


@dataclass
class DenoisingOutput:
    """The denoising groups, decoded by the online decoder after the queries."""

    layers: list[HeadOutput]  # per decoder layer, rows [B, n * M]: group after group
    negative: list[bool]  # [n] which of the groups are negatives (trained to background)


@dataclass
class QueryContrastOutput:
    """Query Contrast's two sides, per decoder layer."""

    groups: list[int]  # the GT groups embedded (indices into ``GTGroups``)
    query_embed: list[Tensor]  # [B, Q, E] the online queries' (projected) embeddings
    gt_embed: list[Tensor]  # [B, n_c * M, E] the EMA decoder's embeddings of those groups
    ema_codes: list[Tensor]  # [B, n_c * M, 8] the EMA decoder's boxes of those groups


@dataclass
class GTDirection:
    """The "ends" direction head's turn logits of the GT boxes themselves (the target: never turn)."""

    logits: Tensor  # [B, M]
    valid: Tensor  # [B, M] bool, real GTs


@dataclass
class GTHeading:
    """The "points" direction head's scores of the GT boxes shown at random headings."""

    scores: Tensor  # [B, M, J]
    target: Tensor  # [B, M] the candidate nearest the true heading
    valid: Tensor  # [B, M] bool, real GTs


@dataclass
class ModelOutput:
    """A forward's outputs (see the module docstring)."""

    heads: list[HeadOutput]  # one per decoder layer
    enc: HeadOutput | None = None  # the class-agnostic proposals over every BEV cell (K = 1)
    query_index: Tensor | None = None  # [B, k] the cells that became queries
    gt_groups: GTGroups | None = None  # training, ConQueR: the noised GT groups
    denoising: DenoisingOutput | None = None
    query_contrast: QueryContrastOutput | None = None
    direction_gt: GTDirection | None = None
    heading_gt: GTHeading | None = None
    # Training without groups: 0 x the parameters no loss term reaches this step (the Query
    # Contrast's), added to the total so that DDP sees every parameter in every step's graph.
    unused: Tensor | None = None

    def require(self, name: str, why: str) -> object:
        """The field ``name`` (dotted for a head's: ``heads[-1].direction``), or an error naming it and ``why``."""
        obj: object = self
        for part in name.split("."):
            attr, _, index = part.partition("[")
            if not hasattr(obj, attr):
                raise ModelOutputError(f"model output has no field {name!r} ({why})")
            obj = getattr(obj, attr)
            if index and obj is not None:
                obj = obj[int(index.rstrip("]"))]
            if obj is None:
                raise ModelOutputError(f"model output lacks {name} ({why})")
        return obj
