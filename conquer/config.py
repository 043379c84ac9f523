"""Typed configs, loaded from TOML files in ``configs/`` and validated before any work.

Every hyper-parameter lives in a dataclass field here, with its default and the source
of that default (paper or released code) in the comment; the TOML files override them.
Unknown keys and values of the wrong type are a :class:`~conquer.errors.ConfigError`
naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from conquer.errors import ConfigError


@dataclass(frozen=True)
class VoxelConfig:
    """Point range, voxel grid and point channels: everything the voxel cache depends on."""

    # x_min, y_min, z_min, x_max, y_max, z_max (m). Paper: [-75.2, 75.2] x [-75.2, 75.2] x [-2, 4].
    point_cloud_range: tuple[float, float, float, float, float, float] = (-75.2, -75.2, -2.0, 75.2, 75.2, 4.0)
    # Paper: 0.1 x 0.1 x 0.15 m (grid 1504 x 1504 x 40).
    voxel_size: tuple[float, float, float] = (0.1, 0.1, 0.15)
    # Released code (paper silent): at most 5 points averaged per voxel (MeanVFE).
    max_points_per_voxel: int = 5
    # Released code: both returns, all five lidars (paper silent).
    returns: tuple[int, ...] = (1, 2)
    # Released code: tanh(intensity) (paper silent); "none" keeps the raw value.
    intensity_transform: Literal["tanh", "none"] = "tanh"

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Voxel grid (nx, ny, nz)."""
        r, s = self.point_cloud_range, self.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / s[i])) for i in range(3))  # type: ignore[return-value]

    def fingerprint(self) -> str:
        """Stable hash of the fields that change a cache's voxels (12 hex digits)."""
        payload = json.dumps(dataclasses.asdict(self), sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class PrepareConfig:
    """What ``conquer prepare`` keeps besides voxels."""

    # Released code: objects beyond 100.5 m are dropped at eval; we keep every label in
    # the cache and filter at use, so one cache serves any range.
    # GT database (for GT-Aug): classes and the minimum points of an object to be kept.
    gt_database_classes: tuple[str, ...] = ("Vehicle", "Pedestrian", "Cyclist")
    # Released code: min 5 points per sampled object.
    gt_database_min_points: int = 5
    # Frames per parquet row group: 1 keeps random access to a single frame cheap.
    frames_per_row_group: int = 1
    # zstd level of the parquet files.
    compression_level: int = 3


@dataclass(frozen=True)
class BackboneConfig:
    """Sparse 3D ResNet-18 + BEV FPN (released code: stride-2 stem 16 -> 32, res2 / res3 / res4
    at 64 / 128 / 256 channels and xy strides 4 / 8 / 16, z-reducing convs, FPN 256 with BN,
    1x1 conv + GroupNorm input projection; EFG ``efg/modeling/backbones/sparse_net.py``,
    ``fpn.py``, ``conquer/.../voxel_detr.py:43-54``)."""

    # Code: a strided 5 -> 16 conv, then 16 -> 16 and 16 -> 32 submanifold convs
    # (sparse_net.py:79-99, stem width 16 for depth 18, stem_out_channels 32).
    stem_channels: tuple[int, ...] = (16, 16, 32)
    # Code: the stem's first conv has stride 2 in x, y and z (sparse_net.py:87); 1 = all
    # stem convs submanifold.
    stem_stride: Literal[1, 2] = 2
    # Code: res2 / res3 / res4 (res1_out_channels 64, doubled per stage; the paper's
    # "dagger" wide model doubles them). Stage i runs at xy stride stem_stride * 2 ** (i + 1).
    stage_channels: tuple[int, ...] = (64, 128, 256)
    blocks_per_stage: tuple[int, ...] = (2, 2, 2)  # paper / code: ResNet-18, two BasicBlocks per stage
    # Code: the sparse grid is one voxel taller than the voxel grid (sparse_net.py:298).
    z_pad: int = 1
    # Code: a (3, 1, 1) stride-(2, 1, 1) conv + BN + ReLU on each map before its height is
    # folded into channels (sparse_net.py:286-294).
    z_reduce: bool = True
    fpn_channels: int = 256  # code
    # Code: BN after the FPN's lateral and output convs (config.yaml fpn.norm: BN); "none" =
    # RetinaNet's biased convs.
    fpn_norm: Literal["bn", "none"] = "bn"
    # Code: only P3 (stride 8) enters the transformer (config.yaml backbone.out_features
    # [p3]); the paper's wide variant decodes P2 (stride 4) from the same pyramid.
    bev_stride: int = 8
    # Voxel features' x, y: "absolute" (code: MeanVFE, the points' mean in the vehicle
    # frame) or "offset" (ours: relative to the voxel centre, so the sparse convolutions see
    # the same input for the same shape anywhere: no position to memorise).
    voxel_xy: Literal["absolute", "offset"] = "absolute"

    @property
    def stage_strides(self) -> tuple[int, ...]:
        """xy stride of each stage: ``stem_stride * 2 ** (i + 1)`` (code: 4, 8, 16)."""
        return tuple(self.stem_stride * 2 ** (i + 1) for i in range(len(self.stage_channels)))


@dataclass(frozen=True)
class TransformerConfig:
    """BoxAttention encoder / decoder (code: d 256, 8 heads, FFN 1024, dropout 0, 5 x 5 points)."""

    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 1024
    dropout: float = 0.0
    encoder_layers: int = 3  # paper
    decoder_layers: int = 3  # paper
    box_points: int = 5  # code: 5 x 5 sampling points per head
    num_queries: int = 1000  # paper: top-k = 1000 proposals
    # Encoder reference windows and the proposals' anchor size, in BEV cells (paper silent).
    # Code: both 0.025 of the range (EFG transformer.py:51, the proposal head refines those
    # windows, transformer.py:63), 4.7 cells of P3's 188 (the wide model's P2: 9.4).
    encoder_window_cells: float = 4.7
    proposal_size_cells: float = 4.7
    # Which encoder proposals become queries. "topk" (paper, code): the k best-scoring BEV
    # cells, so an object's neighbouring cells all become queries and the decoder must
    # learn to suppress the duplicates. "local_max" (ours): cells that are the maximum of
    # their 3 x 3 neighbourhood first (CenterPoint's peak pick), then the rest by score.
    # "nms" (ours, as a two-stage detector's RPN): rotated BEV NMS at
    # ``proposal_nms_iou`` over the best ``proposal_nms_candidates`` x k proposal boxes,
    # survivors first; unlike a fixed 3 x 3 window it keeps adjacent small objects.
    proposal_selection: Literal["topk", "local_max", "nms"] = "topk"
    proposal_nms_iou: float = 0.3
    proposal_nms_candidates: int = 4
    # Where each decoder layer's box embedding (the previous class part + box through a
    # 3-layer MLP) enters the layer. The paper: the boxes are "transformed by a 3-layer MLP
    # and added with the updated query features (initialized as zero)" -- added, but not
    # to which of the layer's inputs, so the code decides. "positional" (code): from the
    # second layer on, DETR's query_pos: added to the self-attention queries / keys and the
    # cross-attention query, never to the values or the residual stream (at the first
    # layer the content is empty and the embedding is the content). "residual" (ours):
    # added into the content before every layer, so it accumulates.
    box_embedding: Literal["positional", "residual"] = "positional"

    def validate(self) -> None:
        if not 0.0 < self.proposal_nms_iou <= 1.0:
            raise ConfigError(f"model.transformer.proposal_nms_iou: must be in (0, 1], got {self.proposal_nms_iou}")
        if self.proposal_nms_candidates < 1:
            raise ConfigError(f"model.transformer.proposal_nms_candidates: must be >= 1, got {self.proposal_nms_candidates}")


@dataclass(frozen=True)
class LossConfig:
    """Hungarian cost and loss weights (paper: focal 1, box 4, GIoU 2)."""

    cls_weight: float = 1.0
    bbox_weight: float = 4.0
    giou_weight: float = 2.0
    # Paper: rotated "3D GIoU"; code: axis-aligned GIoU plus a heading L1 (weight 4).
    giou_mode: Literal["rotated", "axis_aligned"] = "rotated"
    heading_weight: float = 0.0
    # Code: L1 (EFG losses.py:91-92). The paper names smooth L1 but gives neither its beta
    # nor the box coding; on range-normalised codes with beta 1/9 a 1 m centre error (0.0066)
    # sits deep in the quadratic zone, where the pull is ~0.06 of L1's: "smooth_l1" is a switch.
    box_loss: Literal["smooth_l1", "l1"] = "l1"
    smooth_l1_beta: float = 1.0 / 9.0
    # Sizes in the box regression: "code" (fractions of the range, as the released code)
    # or "log" (log sizes: scale-free, so small objects' size errors count; ours).
    size_regression: Literal["code", "log"] = "code"
    # Centres in the box regression: "code" (fractions of the range, as the released code)
    # or "metric" (metres; ours).
    centre_regression: Literal["code", "metric"] = "code"
    # Positives per GT in the encoder's class-agnostic proposal head: 1 = Hungarian (code,
    # Deformable DETR two-stage); k > 1 = the k lowest-cost candidate cells (ours: one-to-many,
    # denser supervision for proposals; the decoder layers stay one-to-one). The candidates
    # are ``encoder_matching``'s: the cells that became queries, or every BEV cell.
    encoder_positives: int = 1
    # Where the encoder head's GTs are matched (paper silent). "topk" (code: the matcher and
    # the box loss see the proposals at the selected top-k cells only; the focal loss still
    # covers every cell, the unselected ones as background): among the cells that became
    # queries (the forward's ``query_index``, whatever ``proposal_selection`` picked them).
    # "all_cells" (ours): among every BEV cell.
    encoder_matching: Literal["topk", "all_cells"] = "topk"
    # Heading in the box regression and matching cost (paper silent). "code" (code): one
    # number, (heading + pi) / 2 pi, under the box L1 / its matching cost (EFG
    # box_coder.py:65-69; its "rad" L1 of weight 4, losses.py:91-92, matcher cost_rad 4 --
    # the same weight as the box codes', so one L1 over both is the code's sum). The network
    # still refines the heading as a rotation of the reference angle (stable across pi
    # flips) and the code is computed from it. "sincos" (ours): the (sin, cos) of the
    # heading. "axis" (ours, SECOND / OpenPCDet style): (sin 2h, cos 2h),
    # blind to a pi turn, plus a binary direction classifier per query (BCE, weight
    # ``direction_weight``, no matching cost) that says whether to turn the box by pi.
    # Where front and back look alike (the synthetic boxes), "sincos" targets for one look
    # alternate between two opposite vectors and blur the axis itself.
    heading_regression: Literal["code", "sincos", "axis"] = "code"
    direction_weight: float = 0.2  # OpenPCDet's dir_weight
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0

    def validate(self) -> None:
        for name in ("cls_weight", "bbox_weight", "giou_weight", "heading_weight", "direction_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"model.loss.{name}: must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ContrastConfig:
    """Query Contrast (ConQueR): noised GT groups through an EMA decoder, InfoNCE on query
    embeddings, auxiliary denoising. Off = Voxel-DETR. Paper-vs-code choices are named
    in the comments; the default follows the paper where it is explicit."""

    enabled: bool = False
    groups: int = 3  # paper: T = 3 noised copies of every GT
    include_original_gts: bool = False  # paper: adding the original GTs to the contrast hurts
    # Box noise. "dn_detr" (paper, DN-DETR): centre shifted by up to scale/2 x size, size
    # scaled by 1 +/- scale; "corners" (code): the box corners moved by +/- scale x size/2.
    box_noise: Literal["dn_detr", "corners"] = "dn_detr"
    box_noise_scale: float = 0.4  # paper and code
    heading_noise_turns: float = 0.04  # code: heading +/- 0.04 turn (paper silent)
    label_flip_prob: float = 0.5  # paper "label noise ratio 0.5" (DN-DETR); code: 0.25
    ema_momentum: float = 0.999  # paper; 0 = the online decoder itself
    tau: float = 0.7  # paper
    # Code (paper silent): 0.2 per decoder layer (EFG conquer/.../voxel_detr.py:243, config.yaml
    # contrastive.loss_coeff). The code takes the mean over the T copies (voxel_detr.py:242),
    # the paper's equation the sum: with the default "sum" and T = 3 the effective weight is
    # 3x the code's (0.6 per layer in the code's terms); "mean" gives the code's.
    weight: float = 0.2
    positives: Literal["each_layer", "last_layer"] = "each_layer"  # paper | code
    negatives: Literal["all", "unmatched"] = "all"  # paper | code
    group_reduction: Literal["sum", "mean"] = "sum"  # paper (equation) | code
    similarity: Literal["cos", "giou", "kd_mse"] = "cos"  # paper default; the others its ablation
    projection: Literal["none", "query", "both"] = "query"  # paper: projector g on queries only
    contrast_layer: Literal["last_ffn", "last_decoder", "second_last_ffn"] = "last_ffn"  # paper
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
    # Components (the paper's ablation): the contrast itself, its multiple noised positives
    # (off = the original GTs are the only positives), the auxiliary denoising loss.
    contrast: bool = True
    multi_positive: bool = True
    denoising: bool = True
    # Denoising negatives (code: DINO's contrastive denoising, EFG cdn.py:32-68; the paper
    # says only "as DN-DETR"): every noised group gets a negative twin, noised by [1, 2) x the
    # positive noise bound (cdn.py:64-65), trained to background (all-zero class target, no box
    # loss: losses.py:174-179 trains only the positive slots' boxes), attending to its positive
    # twin and itself only (cdn.py:93-107). Off (ours): DN-DETR's positive groups only.
    dn_negatives: bool = True
    # Weights of the denoising terms. "ones" (code): class, box, GIoU (and the separate
    # heading L1 where on) all 1 -- EFG's "_dn" keys are absent from the weight dict
    # (heads.py:40-45, 58-61, 84-87), so they enter the sum unweighted (efg/engine/trainer.py:293).
    # "detection" (ours, DN-DETR): the detection loss weights (1 / 4 / 2).
    dn_weights: Literal["ones", "detection"] = "ones"
    denoising_weight: float = 1.0  # ours: a factor on the whole denoising loss (code: 1)

    def validate(self) -> None:
        if not 1 <= self.groups <= 16:
            raise ConfigError(f"model.contrast.groups: must be in 1..16, got {self.groups}")
        if not 0.0 <= self.ema_momentum < 1.0:
            raise ConfigError(f"model.contrast.ema_momentum: must be in [0, 1), got {self.ema_momentum}")
        if self.tau <= 0:
            raise ConfigError(f"model.contrast.tau: must be positive, got {self.tau}")
        if not 0.0 <= self.label_flip_prob <= 1.0:
            raise ConfigError(f"model.contrast.label_flip_prob: must be in [0, 1], got {self.label_flip_prob}")


@dataclass(frozen=True)
class ModelConfig:
    """Voxel-DETR: backbone, transformer, losses, voxel caps."""

    num_classes: int = 3
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    contrast: ContrastConfig = field(default_factory=ContrastConfig)
    # Code: at most 120k voxels per training frame, 150k at evaluation.
    max_voxels_train: int = 120_000
    max_voxels_eval: int = 150_000


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + OneCycle (paper: AdamW, OneCycle, max lr 1e-3; the rest from the released code)."""

    lr: float = 1e-3  # paper
    weight_decay: float = 0.01  # code
    betas: tuple[float, float] = (0.9, 0.99)  # code
    # OneCycle (code, OpenPCDet's adam_onecycle): warm up over pct_start of the steps
    # from lr / div_factor, anneal to lr / div_factor / final_div_factor, momentum
    # (Adam's beta1) cycled between the two values.
    pct_start: float = 0.4
    div_factor: float = 10.0
    final_div_factor: float = 1e4
    momentum_range: tuple[float, float] = (0.85, 0.95)
    # Code: AdamW eps 1e-9 (config.yaml solver.optimizer.eps; torch's default is 1e-8).
    eps: float = 1e-9
    # Learning-rate multiplier of the BoxAttention box projections. The code asks for 0.1x
    # (config.yaml deform_lr_multi, modules/optimizer.py:41-46) but its OneCycleLR gets one
    # max_lr (efg/solver/lr_schedulers.py:209-213), which resets every group to it: the
    # multiplier has no effect, so the code's effective value, 1.0, is the default. 0.1
    # gives the intended 0.1x (our OneCycle peaks each group at its own lr).
    offset_lr_mult: float = 1.0
    # Code: no gradient clipping (0 = off).
    grad_clip: float = 0.0


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (paper: GT-Aug, flip, rotation, scaling, as CenterPoint; values: code)."""

    enabled: bool = True
    gt_aug: bool = True  # paper
    # Code: objects pasted per frame for Vehicle / Pedestrian / Cyclist, min 5 points each.
    gt_aug_samples: tuple[int, int, int] = (15, 10, 10)
    # Code ("fill", EFG efg/data/db_sampler.py:114-118: sample N minus the class's objects
    # already in the frame) or "fixed" (N pasted objects whatever the frame holds; ours).
    gt_aug_count: Literal["fill", "fixed"] = "fill"
    gt_aug_min_points: int = 5
    # Code (the "fade strategy"): no GT-Aug in the last N epochs, a fraction allowed (code:
    # ConQueR 1, Voxel-DETR 1/6: EFG trainer.fade in each experiment's config.yaml:173).
    gt_aug_fade_epochs: float = 1.0
    # Code: flip across each axis with probability 0.5, rotation +/- pi/4, scaling 0.8-1.2.
    flip_axes: tuple[Literal["x", "y"], ...] = ("x", "y")
    flip_prob: float = 0.5
    rotation_range: tuple[float, float] = (-0.7853981633974483, 0.7853981633974483)
    scale_range: tuple[float, float] = (0.8, 1.2)


@dataclass(frozen=True)
class TrainConfig:
    """Training loop settings."""

    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    batch_size: int = 6  # code: 6 frames per GPU (x 8 GPUs)
    epochs: int = 6  # paper
    seed: int = 0
    # Mixed precision on CUDA (ignored on CPU).
    amp: bool = True
    # Loader worker processes per rank.
    workers: int = 2
    # Log every N steps; save checkpoints/last.pt every N steps (and at the end);
    # keep checkpoints/step_<N>.pt every N steps (0 = never).
    log_every: int = 10
    checkpoint_every: int = 100
    keep_every: int = 0
    # Evaluate on --val every N epochs (and at the end); 0 = only at the end.
    eval_every_epochs: int = 1
    # Re-estimate BatchNorm statistics on N training batches before validating (and in
    # best.pt); 0 = off. Short runs need it: the sparse backbone's BN momentum is 0.01.
    precise_bn_batches: int = 0


@dataclass(frozen=True)
class PredictConfig:
    """What ``conquer predict`` writes per frame: the union of the ``top_n`` best (query,
    class) pairs and every pair scoring at least ``score_floor``, so that both of eval's
    selections (top-N, score threshold) come from one file (both values go into its metadata)."""

    # Voxel-DETR (paper): the 300 best pairs per frame, as Deformable DETR's post-process.
    top_n: int = 300
    # ConQueR (paper; code: voxel_detr.py:263 keeps every pair with sigmoid score >= 0.1).
    score_floor: float = 0.1
    # Frames per forward pass (memory only; the predictions do not depend on it).
    batch_size: int = 4

    def validate(self) -> None:
        if self.top_n < 1:
            raise ConfigError(f"predict.top_n: must be >= 1, got {self.top_n}")
        if not 0.0 <= self.score_floor <= 1.0:
            raise ConfigError(f"predict.score_floor: must be in [0, 1], got {self.score_floor}")
        if self.batch_size < 1:
            raise ConfigError(f"predict.batch_size: must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class Config:
    """A whole experiment config (sections are added by later stages)."""

    name: str = "unnamed"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    predict: PredictConfig = field(default_factory=PredictConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Stable hash of the whole config (16 hex digits), e.g. for eval's ``meta``."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; convert lists to tuples, ints to floats."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in args:
            if arg is type(None) and value is None:
                return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (list, dict):
        expected = origin
        if not isinstance(value, expected):
            raise ConfigError(f"{where}: expected a {expected.__name__}, got {type(value).__name__}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is bool or tp is str:
        if not isinstance(value, tp):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
        return value
    return value


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]} (known keys{' of ' + where if where else ''}: "
            f"{', '.join(sorted(names))})"
        )
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate:
        validate()
    return obj


def config_from_dict(data: dict[str, Any]) -> Config:
    """Build and validate a :class:`Config` from a plain dict (as parsed from TOML)."""
    cfg = _build(Config, data, "")
    _check(cfg)
    return cfg


def _check(cfg: Config) -> None:
    v = cfg.voxel
    r, s = v.point_cloud_range, v.voxel_size
    if any(r[i + 3] <= r[i] for i in range(3)):
        raise ConfigError(f"voxel.point_cloud_range: each max must exceed its min, got {list(r)}")
    if any(x <= 0 for x in s):
        raise ConfigError(f"voxel.voxel_size: must be positive, got {list(s)}")
    for i, axis in enumerate("xyz"):
        n = (r[i + 3] - r[i]) / s[i]
        if abs(n - round(n)) > 1e-6:
            raise ConfigError(f"voxel: the {axis} range {r[i + 3] - r[i]:g} m is not a whole number of voxels")
    if v.max_points_per_voxel < 1:
        raise ConfigError("voxel.max_points_per_voxel: must be >= 1")
    if not v.returns or any(x not in (1, 2) for x in v.returns) or len(set(v.returns)) != len(v.returns):
        raise ConfigError(f"voxel.returns: must be [1], [2] or [1, 2], got {list(v.returns)}")
    from conquer.classes import CLASS_NAMES

    t = cfg.model.transformer
    if t.d_model % t.num_heads:
        raise ConfigError(f"model.transformer: d_model {t.d_model} is not divisible by num_heads {t.num_heads}")
    b = cfg.model.backbone
    if len(b.blocks_per_stage) != len(b.stage_channels):
        raise ConfigError("model.backbone: blocks_per_stage and stage_channels must have the same length")
    if not b.stem_channels or not b.stage_channels or any(n < 1 for n in b.blocks_per_stage):
        raise ConfigError("model.backbone: needs a stem layer and stages of at least one block each")
    if b.z_pad < 0:
        raise ConfigError(f"model.backbone.z_pad: must be >= 0, got {b.z_pad}")
    if b.fpn_channels != t.d_model:
        raise ConfigError(f"model.backbone.fpn_channels ({b.fpn_channels}) must equal model.transformer.d_model ({t.d_model})")
    if t.d_model % 32:
        raise ConfigError(f"model.transformer.d_model ({t.d_model}) must be a multiple of 32 (GroupNorm(32) input projection)")
    if b.bev_stride not in b.stage_strides:
        raise ConfigError(f"model.backbone.bev_stride must be a stage stride ({', '.join(map(str, b.stage_strides))}), "
                          f"got {b.bev_stride}")
    bad = [c for c in cfg.prepare.gt_database_classes if c not in CLASS_NAMES]
    if bad:
        raise ConfigError(f"prepare.gt_database_classes: unknown class {bad[0]!r} (known: {', '.join(CLASS_NAMES)})")


def _read_toml(path: Path, chain: tuple[Path, ...] = (), visited: list[Path] | None = None) -> dict[str, Any]:
    """A config file as a dict, with its ``base = "other.toml"`` (relative to it) merged
    underneath; ``visited`` collects the files read, the file itself first."""
    if visited is not None:
        visited.append(path.resolve())
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.__class__.__name__}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: expected a file name, got {base!r}")
    base_path = (path.parent / base).resolve()
    if base_path in chain or base_path == path.resolve():
        raise ConfigError(f"{path}: base files form a cycle through {base_path.name}")
    return merge_dicts(_read_toml(base_path, chain + (path.resolve(),), visited), data)


def config_files(path: str | Path) -> list[Path]:
    """A config file and the base files under it (what its contents depend on)."""
    visited: list[Path] = []
    _read_toml(Path(path), visited=visited)
    return visited


def merge_dicts(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, tables merged key by key (a value in ``top`` wins)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge_dicts(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Dotted-key overrides (``{"model.contrast.tau": 0.5}``) applied to a config dict."""
    out = data
    for key, value in overrides.items():
        parts = key.split(".")
        if not all(parts):
            raise ConfigError(f"bad override key {key!r}")
        nested: Any = value
        for part in reversed(parts):
            nested = {part: nested}
        out = merge_dicts(out, nested)
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``"model.contrast.tau=0.5"`` -> ``("model.contrast.tau", 0.5)``; the value is read as TOML."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word: a string
    return key.strip(), value


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> Config:
    """Load a TOML config file (its ``base`` file underneath, ``overrides`` on top), with
    one clear error for a missing, malformed or invalid file."""
    path = Path(path)
    data = _read_toml(path)
    try:
        return config_from_dict(apply_overrides(data, overrides or {}))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def config_to_toml(cfg: Config) -> str:
    """The resolved config (every value, defaults included) as TOML; loads back to ``cfg``."""
    import tomli_w

    def plain(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    header = f"# Resolved config of run {cfg.name!r}: every value, defaults included (written by conquer train).\n"
    return header + tomli_w.dumps(plain(cfg.to_dict()))
