"""Config sections of the detector: sparse backbone + BEV FPN, transformer, losses, direction head;
ConQueR's sections are in :mod:`conquer.config.conquer_parts`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from conquer.config.checks import check_choices, check_non_negative
from conquer.config.conquer_parts import DenoisingConfig, EmaConfig, NoisedGTConfig, QueryContrastConfig
from conquer.errors import ConfigError


@dataclass(frozen=True)
class BackboneConfig:
    """Sparse 3D ResNet-18 + BEV FPN (released code: stride-2 stem 16 -> 32, res2 / res3 / res4
    at 64 / 128 / 256 channels and xy strides 4 / 8 / 16, z-reducing convs, FPN 256 with BN,
    1x1 conv + GroupNorm input projection; EFG ``efg/modeling/backbones/sparse_net.py``,
    ``fpn.py``, ``conquer/.../voxel_detr.py:43-54``)."""

    SECTION: ClassVar[str] = "model.backbone"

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
    # BatchNorm of the sparse backbone. Code: torch's BatchNorm1d defaults, eps 1e-5 and
    # momentum 0.1 (EFG efg/modeling/common/blocks.py:365-366 via sparse_net.py's get_norm);
    # OpenPCDet's sparse backbones use 1e-3 / 0.01 (a slower running average).
    bn_eps: float = 1e-5
    bn_momentum: float = 0.1

    @property
    def stage_strides(self) -> tuple[int, ...]:
        """xy stride of each stage: ``stem_stride * 2 ** (i + 1)`` (code: 4, 8, 16)."""
        return tuple(self.stem_stride * 2 ** (i + 1) for i in range(len(self.stage_channels)))

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if len(self.blocks_per_stage) != len(self.stage_channels):
            raise ConfigError("model.backbone: blocks_per_stage and stage_channels must have the same length")
        if not self.stem_channels or not self.stage_channels or any(n < 1 for n in self.blocks_per_stage):
            raise ConfigError("model.backbone: needs a stem layer and stages of at least one block each")
        if self.bn_eps <= 0 or not 0.0 <= self.bn_momentum <= 1.0:
            raise ConfigError(f"model.backbone: bn_eps must be > 0 and bn_momentum in [0, 1], "
                              f"got {self.bn_eps} / {self.bn_momentum}")
        if self.z_pad < 0:
            raise ConfigError(f"model.backbone.z_pad: must be >= 0, got {self.z_pad}")
        if self.bev_stride not in self.stage_strides:
            raise ConfigError("model.backbone.bev_stride must be a stage stride "
                              f"({', '.join(map(str, self.stage_strides))}), "
                              f"got {self.bev_stride}")


@dataclass(frozen=True)
class TransformerConfig:
    """BoxAttention encoder / decoder (code: d 256, 8 heads, FFN 1024, dropout 0, 5 x 5 points)."""

    SECTION: ClassVar[str] = "model.transformer"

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
    # Look forward twice (DINO; paper silent, code): each decoder layer's box is its delta
    # applied to the previous layer's box *with* its gradient, so a layer's box loss also
    # trains the layer before (EFG voxel_detr.py:170-177 recomputes every head on the
    # un-detached inter_references of transformer.py:315). The boxes that steer the next
    # layer's attention and box MLP stay detached (transformer.py:310-313). False: each
    # layer refines a detached box (Deformable DETR).
    look_forward_twice: bool = True
    # BoxAttention's box offsets. "code" (EFG modules/box_attention.py:52-60, 80): the
    # offset layer's bias drawn from U(0, 1) (its weight zero), so each head starts from its
    # own shifted, enlarged and (in the decoder) turned window, and angle offsets in 1/16
    # of a turn. "zero" (ours): zero bias (every head starts on the reference box) and
    # angle offsets in radians.
    box_attention_init: Literal["code", "zero"] = "code"
    # How a head's box size is refined. "exp" (ours): ref * exp(offset / 8), clamped to
    # 1/16..16x, never zero or negative. "additive_relu" (BoxeR, the released code,
    # box_attention.py:84-91): relu(ref * (1 + offset / 8)), the same to first order, but a
    # negative size collapses the grid to one point and stops its gradient.
    box_attention_size: Literal["exp", "additive_relu"] = "exp"
    # What the proposal head reads. "none" (code: Det3DHead straight on the encoder memory,
    # EFG transformer.py:63, voxel_detr.py:69-75); "linear_norm" (ours, Deformable DETR's
    # two-stage: a Linear + LayerNorm of the memory first).
    proposal_projection: Literal["none", "linear_norm"] = "none"
    # The proposals' anchor height and z (their x, y: the cell; size: proposal_size_cells).
    # "code": z and height codes 0.5, the sigmoid's centre (EFG transformer.py:53-54): with
    # the code's z coding over [-10, 10] m, z = 0 m and a 10 m height. "object" (ours): a
    # 1.7 m tall object standing on z = 0.
    proposal_anchor: Literal["code", "object"] = "code"
    # The heading inside the decoder. "sincos" (ours): (sin, cos), refined as a rotation of
    # the reference angle (stable across pi flips), the proposals' anchors at heading 0; the
    # box MLPs and the Query Contrast read K + 8 values. "sigmoid" (the released code,
    # heads.py:78, transformer.py:54): one code (heading + pi) / 2 pi refined in
    # inverse-sigmoid space (saturated near +/- pi), the anchors at its saturated end, K + 7
    # values read.
    heading_code: Literal["sincos", "sigmoid"] = "sincos"

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if self.d_model % self.num_heads:
            raise ConfigError(f"model.transformer: d_model {self.d_model} is not divisible by "
                              f"num_heads {self.num_heads}")
        if self.d_model % 32:
            raise ConfigError(f"model.transformer.d_model ({self.d_model}) must be a multiple of 32 "
                              "(GroupNorm(32) input projection)")
        if not 0.0 < self.proposal_nms_iou <= 1.0:
            raise ConfigError(f"model.transformer.proposal_nms_iou: must be in (0, 1], got {self.proposal_nms_iou}")
        if self.proposal_nms_candidates < 1:
            raise ConfigError("model.transformer.proposal_nms_candidates: must be >= 1, "
                              f"got {self.proposal_nms_candidates}")


@dataclass(frozen=True)
class LossConfig:
    """The loss terms and their weights (paper: focal 1, box 4, GIoU 2); the matching costs are ``model.matcher``'s."""

    SECTION: ClassVar[str] = "model.loss"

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
    # With ``model.direction.head = "ends"``: the direction BCE on the GT boxes themselves
    # (whose target is always "do not turn"; the head is antisymmetric, so that is a balanced
    # target), normalised as the other terms by the GT count.
    direction_gt_weight: float = 0.2
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0

    def weights(self) -> dict[str, float]:
        """The weight of each loss term of a head, by the term's name."""
        return {"cls": self.cls_weight, "bbox": self.bbox_weight, "giou": self.giou_weight,
                "heading": self.heading_weight, "direction": self.direction_weight}

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        check_non_negative(self, self.SECTION, ("cls_weight", "bbox_weight", "giou_weight", "heading_weight",
                                                "direction_weight", "direction_gt_weight"))


@dataclass(frozen=True)
class MatcherConfig:
    """The Hungarian matching's cost weights (DETR's ``set_cost_*``), apart from the loss
    weights so that a loss weight does not move the matching. Code: the loss coefficients
    (EFG config.yaml:79-82, ``class_weight: ${model.loss.class_loss_coef}`` ..., into
    heads.py:35-38's ``cost_*``), so the defaults are ``model.loss``'s; the vectors the costs
    compare are the losses' (``model.loss.giou_mode``, ``heading_regression``, ...)."""

    SECTION: ClassVar[str] = "model.matcher"

    cls_cost: float = 1.0
    bbox_cost: float = 4.0
    giou_cost: float = 2.0
    # Code: 4 (its cost_rad, beside the axis-aligned GIoU); 0 with the rotated GIoU (paper).
    heading_cost: float = 0.0

    def __post_init__(self) -> None:
        check_non_negative(self, self.SECTION, ("cls_cost", "bbox_cost", "giou_cost", "heading_cost"))


@dataclass(frozen=True)
class DirectionConfig:
    """Where the direction logit of ``model.loss.heading_regression = "axis"`` comes from (ours;
    the paper and the released code regress the full heading, no direction).

    "mlp": one more output of each prediction head's box MLP, read from the query's state
    (SECOND / OpenPCDet's direction classifier). "points": the full heading, from a small
    PointNet that scores ``bins`` candidate headings of the last layer's boxes on the input
    voxels around them (:mod:`conquer.models.direction_points`): it sets the axis as well as
    the front, which a small, square box (a pedestrian) needs. "ends": a head that compares
    the two ends of the predicted box (:mod:`conquer.models.direction_head`): the BEV map
    sampled on a grid in the box's front half and the mirror grid in its back half, an MLP
    scoring each ordering, the logit their difference, so a box turned by pi gets exactly the
    opposite logit. Both also learn from every GT box directly
    (``model.loss.direction_gt_weight``), not only from the queries matched to one.
    """

    SECTION: ClassVar[str] = "model.direction"

    head: Literal["mlp", "ends", "points"] = "mlp"
    # "points": the voxels read per box (the nearest in BEV to its centre) and the candidate
    # headings (2 pi / bins apart).
    neighbours: int = 48
    bins: int = 16
    # The map the "ends" head samples: "backbone" (a backbone stage's BEV map at
    # ``stride``, 0 = the finest stage: the local shape) or "memory" (the encoder memory).
    source: Literal["backbone", "memory"] = "backbone"
    stride: int = 0
    channels: int = 32  # the sampled map projected (1x1 conv) to this width
    points: tuple[int, int] = (2, 2)  # sampling grid of each half: along the box, across it
    # Each half's grid spans at least this far from the centre (m): a pedestrian's halves
    # are a fraction of a BEV cell, where a bilinear read barely differs.
    min_half_length: float = 0.0
    hidden: int = 64

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if self.stride < 0 or min(self.channels, self.hidden, self.neighbours, *self.points) < 1 or self.bins < 2:
            raise ConfigError("model.direction: stride must be >= 0, channels, hidden, neighbours and points >= 1, "
                              "bins >= 2")
        if self.min_half_length < 0:
            raise ConfigError("model.direction.min_half_length must be >= 0")


@dataclass(frozen=True)
class ModelConfig:
    """Voxel-DETR (backbone, transformer, losses, voxel caps) and ConQueR's additions."""

    SECTION: ClassVar[str] = "model"

    num_classes: int = 3
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    direction: DirectionConfig = field(default_factory=DirectionConfig)
    # ConQueR's additions (conquer/config/conquer_parts.py): all off = Voxel-DETR.
    noised_gts: NoisedGTConfig = field(default_factory=NoisedGTConfig)
    denoising: DenoisingConfig = field(default_factory=DenoisingConfig)
    query_contrast: QueryContrastConfig = field(default_factory=QueryContrastConfig)
    ema: EmaConfig = field(default_factory=EmaConfig)
    # Code: at most 120k voxels per training frame, 150k at evaluation.
    max_voxels_train: int = 120_000
    max_voxels_eval: int = 150_000
    # Which voxels a frame above the cap keeps. "random" (ours): a seeded uniform subset.
    # "first_met" (the released code's points_to_voxel, EFG efg/geometry/point_cloud_ops.py:
    # 57-107): the first voxels met in the shuffled point order, which favours voxels with many
    # points, each with its points met before the visit stops.
    voxel_cap_rule: Literal["random", "first_met"] = "random"
    # The z range the box codes span (centre z and height as fractions of it; paper
    # silent). "code": [-10, 10] m whatever the point range (EFG modules/box_coder.py:42,
    # 59-63: z_normalizer 10); "range" (ours): the point range's z extent (6 m for WOD), so a
    # z error weighs 20/6 = 3.3x more in code space.
    z_coding: Literal["code", "range"] = "code"

    @property
    def uses_gt_groups(self) -> bool:
        """Whether training builds noised GT groups: ConQueR's denoising or Query Contrast is on."""
        return self.denoising.enabled or self.query_contrast.enabled

    @property
    def method(self) -> str:
        """"ConQueR" where either of its losses is on, else "Voxel-DETR"."""
        return "ConQueR" if self.uses_gt_groups else "Voxel-DETR"

    @property
    def z_code_range(self) -> tuple[float, float] | None:
        """The box coder's z range: (-10, 10) m with ``z_coding = "code"``, None = the point range."""
        return (-10.0, 10.0) if self.z_coding == "code" else None

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        b, t = self.backbone, self.transformer
        if b.fpn_channels != t.d_model:
            raise ConfigError(f"model.backbone.fpn_channels ({b.fpn_channels}) must equal "
                              f"model.transformer.d_model ({t.d_model})")
        d = self.direction
        if d.head != "mlp" and self.loss.heading_regression != "axis":
            raise ConfigError(f'model.direction.head = "{d.head}" needs model.loss.heading_regression = "axis" '
                              f"(the heading it turns), got {self.loss.heading_regression!r}")
        if d.head == "ends" and d.source == "backbone" and d.stride and d.stride not in b.stage_strides:
            raise ConfigError(f"model.direction.stride must be a stage stride "
                              f"({', '.join(map(str, b.stage_strides))}) or 0, got {d.stride}")

    @property
    def direction_stride(self) -> int | None:
        """The backbone stride the "ends" direction head samples (None: it reads the memory, or no such head)."""
        d = self.direction
        if d.head != "ends" or d.source != "backbone":
            return None
        return d.stride or min(self.backbone.stage_strides)
