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
    """Sparse 3D ResNet-18 + BEV FPN (released code: stem 16->32, stages 64/128/256, FPN 256)."""

    stem_channels: tuple[int, ...] = (16, 32)  # code
    stage_channels: tuple[int, ...] = (32, 64, 128, 256)  # code (the "dagger" wide model doubles them)
    blocks_per_stage: tuple[int, ...] = (2, 2, 2, 2)  # ResNet-18: two BasicBlocks per stage
    fpn_channels: int = 256  # code
    bev_stride: int = 8  # code: only the stride-8 map (P3) enters the transformer; wide: 4
    # Voxel features' x, y: "absolute" (code: MeanVFE, the points' mean in the vehicle
    # frame) or "offset" (ours: relative to the voxel centre, so the sparse convolutions see
    # the same input for the same shape anywhere: no position to memorise).
    voxel_xy: Literal["absolute", "offset"] = "absolute"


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
    # Encoder reference windows and initial proposal size, in BEV cells (paper and code
    # silent on our reading; our choice).
    encoder_window_cells: float = 4.0
    proposal_size_cells: float = 2.0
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
    # Paper: smooth L1; code: L1.
    box_loss: Literal["smooth_l1", "l1"] = "smooth_l1"
    smooth_l1_beta: float = 1.0 / 9.0
    # Sizes in the box regression: "code" (fractions of the range, as the released code)
    # or "log" (log sizes: scale-free, so small objects' size errors count; ours).
    size_regression: Literal["code", "log"] = "code"
    # Centres in the box regression: "code" (fractions of the range, as the released code)
    # or "metric" (metres; ours).
    centre_regression: Literal["code", "metric"] = "code"
    # Positives per GT in the encoder's class-agnostic proposal head: 1 = Hungarian (code,
    # Deformable DETR two-stage); k > 1 = the k lowest-cost BEV cells (ours: one-to-many,
    # denser supervision for proposals; the decoder layers stay one-to-one).
    encoder_positives: int = 1
    # Heading in the box regression and matching cost: "sincos" (paper and code: the
    # (sin, cos) of the heading) or "axis" (ours, SECOND / OpenPCDet style): (sin 2h, cos 2h),
    # blind to a pi turn, plus a binary direction classifier per query (BCE, weight
    # ``direction_weight``, no matching cost) that says whether to turn the box by pi.
    # Where front and back look alike (the synthetic boxes), "sincos" targets for one look
    # alternate between two opposite vectors and blur the axis itself.
    heading_regression: Literal["sincos", "axis"] = "sincos"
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
    weight: float = 0.2  # code (paper silent)
    positives: Literal["each_layer", "last_layer"] = "each_layer"  # paper | code
    negatives: Literal["all", "unmatched"] = "all"  # paper | code
    group_reduction: Literal["sum", "mean"] = "sum"  # paper (equation) | code
    similarity: Literal["cos", "giou", "kd_mse"] = "cos"  # paper default; the others its ablation
    projection: Literal["none", "query", "both"] = "query"  # paper: projector g on queries only
    contrast_layer: Literal["last_ffn", "last_decoder", "second_last_ffn"] = "last_ffn"  # paper
    embed_dim: int = 0  # width of h and g; 0 = d_model (ours: paper and code silent on our reading)
    # Components (the paper's ablation): the contrast itself, its multiple noised positives
    # (off = the original GTs are the only positives), the auxiliary denoising loss.
    contrast: bool = True
    multi_positive: bool = True
    denoising: bool = True
    denoising_weight: float = 1.0  # DN-DETR: the same weights as the detection loss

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
    # Code: 0.1x learning rate on the BoxAttention sampling offsets.
    offset_lr_mult: float = 0.1
    # Code: no gradient clipping (0 = off).
    grad_clip: float = 0.0


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (paper: GT-Aug, flip, rotation, scaling, as CenterPoint; values: code)."""

    enabled: bool = True
    gt_aug: bool = True  # paper
    # Code: objects pasted per frame for Vehicle / Pedestrian / Cyclist, min 5 points each.
    gt_aug_samples: tuple[int, int, int] = (15, 10, 10)
    gt_aug_min_points: int = 5
    # Code (the "fade strategy"): no GT-Aug in the last N epochs.
    gt_aug_fade_epochs: int = 1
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
class Config:
    """A whole experiment config (sections are added by later stages)."""

    name: str = "unnamed"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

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
    if b.fpn_channels != t.d_model:
        raise ConfigError(f"model.backbone.fpn_channels ({b.fpn_channels}) must equal model.transformer.d_model ({t.d_model})")
    if b.bev_stride not in [2**i for i in range(len(b.stage_channels))]:
        raise ConfigError(f"model.backbone.bev_stride must be a stage stride (1, 2, 4, ...), got {b.bev_stride}")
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
