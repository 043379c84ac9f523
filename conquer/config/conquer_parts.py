"""What ConQueR adds to Voxel-DETR, one section per concept: the noised GT copies
(``model.noised_gts``), the auxiliary denoising loss on them (``model.denoising``), the
Query Contrast loss (``model.query_contrast``) and the EMA decoder it reads its GT side from
(``model.ema``). Voxel-DETR is both losses off (the defaults); ConQueR both on. Paper-vs-code
choices are named in the comments; the default follows the paper where it is explicit.

These sections replace the former ``model.contrast``; :data:`RENAMED` maps each of its keys
to where it lives now, so an old config is refused with the new key's name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from conquer.config.checks import check_choices, check_non_negative
from conquer.errors import ConfigError


@dataclass(frozen=True)
class NoisedGTConfig:
    """The noised copies of every GT box (DN-DETR): the denoising loss's inputs and the
    Query Contrast's positives (through the EMA decoder)."""

    SECTION: ClassVar[str] = "model.noised_gts"

    groups: int = 3  # paper: T = 3 noised copies of every GT
    # Box noise. "dn_detr" (paper, DN-DETR): centre shifted by up to scale/2 x size, size
    # scaled by 1 +/- scale; "corners" (code): the box corners moved by +/- scale x size/2.
    box_noise: Literal["dn_detr", "corners"] = "dn_detr"
    box_noise_scale: float = 0.4  # paper and code
    heading_noise_turns: float = 0.04  # code: heading +/- 0.04 turn (paper silent)
    label_flip_prob: float = 0.5  # paper "label noise ratio 0.5" (DN-DETR); code: 0.25

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if not 1 <= self.groups <= 16:
            raise ConfigError(f"{self.SECTION}.groups: must be in 1..16, got {self.groups}")
        if not 0.0 <= self.label_flip_prob <= 1.0:
            raise ConfigError(f"{self.SECTION}.label_flip_prob: must be in [0, 1], got {self.label_flip_prob}")
        if self.box_noise_scale < 0 or self.heading_noise_turns < 0:
            raise ConfigError(f"{self.SECTION}: box_noise_scale and heading_noise_turns must be >= 0")


@dataclass(frozen=True)
class DenoisingConfig:
    """The auxiliary denoising loss (paper: "as DN-DETR"): each noised copy, decoded by the
    online decoder behind an attention mask, must recover its GT."""

    SECTION: ClassVar[str] = "model.denoising"

    enabled: bool = False  # ConQueR: on (paper); Voxel-DETR: off
    # Negative groups (code: DINO's contrastive denoising, EFG cdn.py:32-68; the paper says
    # only "as DN-DETR"): every noised group gets a negative twin, noised by [1, 2) x the
    # positive noise bound (cdn.py:64-65), trained to background (all-zero class target, no box
    # loss: losses.py:174-179 trains only the positive slots' boxes), attending to its positive
    # twin and itself only (cdn.py:93-107). Off (ours): DN-DETR's positive groups only.
    negative_groups: bool = True
    # Whether each frame's last GT is a positive too (ours: every GT). False (the released
    # code, losses.py:161 builds the positives with arange(0, n - 1), which looks like a
    # slip): the last GT's copies are matched to nothing, so their class target is
    # background and they have no box terms.
    last_gt_positive: bool = True
    # Whether the class loss also covers the padding slots (a frame's slots beyond its GT
    # count in the batch's groups), trained to background. False (ours): real slots only.
    # True (the released code: its focal loss runs over the whole denoising tensor,
    # losses.py:174-179 with cdn.py's padding).
    padding_in_class_loss: bool = False
    # Each term's weight. Code: 1 each -- EFG's "_dn" keys are absent from the weight dict
    # (heads.py:40-45, 58-61, 84-87), so they enter the sum unweighted (efg/engine/trainer.py:293).
    # DN-DETR weighs them as the detection loss (model.loss: 1 / 4 / 2). The heading L1 counts
    # only where model.loss.heading_weight is on; no direction term (a copy keeps its GT's heading).
    cls_weight: float = 1.0
    bbox_weight: float = 1.0
    giou_weight: float = 1.0
    heading_weight: float = 1.0

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        check_non_negative(self, self.SECTION, ("cls_weight", "bbox_weight", "giou_weight", "heading_weight"))

    def weights(self) -> dict[str, float]:
        """The weight of each denoising loss term, by the term's name."""
        return {"cls": self.cls_weight, "bbox": self.bbox_weight, "giou": self.giou_weight,
                "heading": self.heading_weight}


@dataclass(frozen=True)
class EmaConfig:
    """The EMA copy of the decoder layers and heads that embeds the GT side of the Query Contrast."""

    SECTION: ClassVar[str] = "model.ema"

    momentum: float = 0.999  # paper; 0 = the online decoder itself

    def __post_init__(self) -> None:
        if not 0.0 <= self.momentum < 1.0:
            raise ConfigError(f"{self.SECTION}.momentum: must be in [0, 1), got {self.momentum}")


@dataclass(frozen=True)
class QueryContrastConfig:
    """The Query Contrast loss: InfoNCE between the online queries' embeddings and the EMA
    decoder's embeddings of the noised GT copies (paper, eq. 3)."""

    SECTION: ClassVar[str] = "model.query_contrast"

    enabled: bool = False  # ConQueR: on (paper); Voxel-DETR: off
    tau: float = 0.7  # paper
    # The weight is the one number the paper does not give, so its scale is the code's: 0.2
    # per decoder layer on the *mean* over the T copies (EFG conquer/.../voxel_detr.py:242-243,
    # config.yaml contrastive.loss_coeff), i.e. 0.2 / T per copy. The paper's equation sums
    # over the copies ("sum"): with the same weight that is T times the code's scale, so "sum"
    # needs weight 0.2 / T to train as the code did.
    weight: float = 0.2
    group_reduction: Literal["sum", "mean"] = "mean"  # code (with its weight) | paper's equation
    positives: Literal["each_layer", "last_layer"] = "each_layer"  # paper | code
    negatives: Literal["all", "unmatched"] = "all"  # paper | code
    # Several noised positives per GT (paper); off = the original GTs are the only positives.
    multi_positive: bool = True
    include_original_gts: bool = False  # paper: adding the original GTs to the contrast hurts
    similarity: Literal["cos", "giou", "kd_mse"] = "cos"  # paper default; the others its ablation
    projection: Literal["none", "query", "both"] = "query"  # paper: projector g on queries only
    layer: Literal["last_ffn", "last_decoder", "second_last_ffn"] = "last_ffn"  # paper
    # What "last_ffn" embeds besides the class logits. "box" (code: the refined box,
    # cat(outputs_class, outputs_coord), EFG conquer/.../voxel_detr.py:222 with heads.py:78,
    # in code space, not metres: there 3 + 7 sigmoid-space codes, the projector's input width
    # 10 at voxel_detr.py:102; here K + 8 codes, heading as (sin, cos)); the paper's Fig. 2
    # also feeds the head's predictions. "delta" (ours, the ablation): the box MLP's raw
    # output (refinement deltas and the direction logit), blind to where the query sits, so
    # well-placed queries of one class look alike.
    embed_input: Literal["box", "delta"] = "box"
    # Head that turns the EMA decoder's hidden states into the GT side's features. "online"
    # (code; paper silent): the online prediction heads, without gradient (EFG applies
    # transformer.decoder.detection_head to the EMA rows, voxel_detr.py:170-175, and detaches
    # them, voxel_detr.py:223); the EMA heads still refine the EMA decoder's boxes between
    # layers (transformer.py:84 copies the decoder with its head, transformer.py:308).
    # "ema" (ours): the EMA copy of the heads.
    gt_head: Literal["online", "ema"] = "online"
    embed_dim: int = 0  # width of h and g; 0 = d_model (ours: paper and code silent on our reading)
    # What the loss is divided by. "world_mean" (ours, as the detection losses): the GT count
    # averaged over the ranks, so every GPU's term has the same scale. "local" (the released
    # code, voxel_detr.py:244: ``/ num_gts``, this rank's batch): the same on one process.
    normaliser: Literal["world_mean", "local"] = "world_mean"

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if self.tau <= 0:
            raise ConfigError(f"{self.SECTION}.tau: must be positive, got {self.tau}")
        if self.weight < 0 or self.embed_dim < 0:
            raise ConfigError(f"{self.SECTION}: weight and embed_dim must be >= 0")

    @property
    def uses_embeddings(self) -> bool:
        """Whether the loss compares embeddings (the MLPs h and g exist): the GIoU similarity compares boxes."""
        return self.enabled and self.similarity != "giou"

    @property
    def uses_original_gts(self) -> bool:
        """Whether the GT groups include the original GTs for the contrast (included, or its only positives)."""
        return self.enabled and (self.include_original_gts or not self.multi_positive)


_QC = QueryContrastConfig.SECTION
_DN_WEIGHTS = ", ".join(f"{DenoisingConfig.SECTION}.{k}_weight" for k in ("cls", "bbox", "giou", "heading"))
#: The former ``model.contrast`` keys and where each lives now (an old key is refused with this).
RENAMED: dict[str, str] = {
    "model.contrast.enabled": f"{_QC}.enabled and {DenoisingConfig.SECTION}.enabled (ConQueR: both true)",
    "model.contrast.contrast": f"{_QC}.enabled",
    "model.contrast.denoising": f"{DenoisingConfig.SECTION}.enabled",
    "model.contrast.dn_negatives": f"{DenoisingConfig.SECTION}.negative_groups",
    "model.contrast.dn_weights": f"{_DN_WEIGHTS} (\"ones\": 1 each; \"detection\": model.loss's)",
    "model.contrast.denoising_weight": f"{_DN_WEIGHTS} (a factor on each)",
    "model.contrast.ema_momentum": f"{EmaConfig.SECTION}.momentum",
    "model.contrast.contrast_layer": f"{_QC}.layer",
    **{f"model.contrast.{k}": f"{NoisedGTConfig.SECTION}.{k}"
       for k in ("groups", "box_noise", "box_noise_scale", "heading_noise_turns", "label_flip_prob")},
    **{f"model.contrast.{k}": f"{_QC}.{k}"
       for k in ("tau", "weight", "group_reduction", "positives", "negatives", "multi_positive",
                 "include_original_gts", "similarity", "projection", "embed_input", "gt_head", "embed_dim")},
}


def renamed_key_message(key: str) -> str | None:
    """Where a former ``model.contrast`` key (or the section itself) lives now; None for any other key."""
    if key in RENAMED:
        return f"{key} is now {RENAMED[key]}"
    if key == "model.contrast" or key.startswith("model.contrast."):
        return (f"{key}: the model.contrast section is split into {NoisedGTConfig.SECTION}, "
                f"{DenoisingConfig.SECTION}, {_QC} and {EmaConfig.SECTION} (docs/model.md)")
    return None
