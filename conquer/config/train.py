"""Config sections of training (optimiser, augmentation, loop) and of ``conquer predict``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from conquer.classes import CLASS_NAMES
from conquer.config.checks import check_choices
from conquer.errors import ConfigError


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + OneCycle (paper: AdamW, OneCycle, max lr 1e-3; the rest from the released code)."""

    SECTION: ClassVar[str] = "train.optim"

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

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)



@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (paper: GT-Aug, flip, rotation, scaling, as CenterPoint; values: code)."""

    SECTION: ClassVar[str] = "train.augment"

    enabled: bool = True
    # The steps in the order they run (OpenPCDet's DATA_AUGMENTOR list; paper / code: GT-Aug,
    # then flip, rotation, scaling); one left out does not run. "gt_aug" also needs gt_aug on.
    steps: tuple[Literal["gt_aug", "flip", "rotate", "scale"], ...] = ("gt_aug", "flip", "rotate", "scale")
    gt_aug: bool = True  # paper
    # Code: objects pasted per frame for Vehicle / Pedestrian / Cyclist, min 5 points each.
    gt_aug_samples: tuple[int, int, int] = (15, 10, 10)
    # Code ("fill", EFG efg/data/db_sampler.py:114-118: sample N minus the class's objects
    # already in the frame) or "fixed" (N pasted objects whatever the frame holds; ours).
    gt_aug_count: Literal["fill", "fixed"] = "fill"
    gt_aug_min_points: int = 5
    # Code (the "fade strategy"): no GT-Aug in the last N epochs (a fraction allowed). Both
    # of the code's models fade for the last of their 6 epochs: ConQueR's env.py:14-15 counts
    # fade = 1 in epochs; Voxel-DETR's env.py:13 counts its fade = 0.166666 as a fraction of
    # all the iterations (vd/config.yaml:159), 1/6 of 6 epochs = the last epoch again.
    gt_aug_fade_epochs: float = 1.0
    # Scene points inside a pasted box. Code: kept (EFG efg/data/augmentations3d.py:105,
    # 139-142: rm_points_after_sample defaults to False and the config leaves it); True
    # (OpenPCDet's remove_points_in_boxes): removed, so a pasted object is not mixed with
    # what stood there.
    gt_aug_remove_points: bool = False
    # How the objects are drawn. "stateless" (ours): per frame a draw without replacement seeded
    # by (seed, epoch, frame), the frame's own objects excluded, touching candidates dropped
    # greedily in random order: the same in any loader worker, on any GPU count and after a
    # resume. "queue" (the released code, EFG efg/data/db_sampler.py:15-61, 176-204): per class
    # the next objects of a shuffled queue held by each loader process (each rank its slice),
    # reshuffled when used up; class after class, a candidate touching a box or a later
    # candidate is dropped. It depends on which process a frame lands in and restarts on resume.
    gt_aug_sampling: Literal["stateless", "queue"] = "stateless"
    # Code: flip across each axis with probability 0.5, rotation +/- pi/4, scaling 0.8-1.2.
    flip_axes: tuple[Literal["x", "y"], ...] = ("x", "y")
    flip_prob: float = 0.5
    rotation_range: tuple[float, float] = (-0.7853981633974483, 0.7853981633974483)
    scale_range: tuple[float, float] = (0.8, 1.2)

    @property
    def gt_aug_classes(self) -> list[str]:
        """The classes GT-Aug pastes (a count above 0 in ``gt_aug_samples``)."""
        return [c for c, n in zip(CLASS_NAMES, self.gt_aug_samples) if n]

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if len(set(self.steps)) != len(self.steps):
            raise ConfigError(f"{self.SECTION}.steps: each step at most once, got {list(self.steps)}")



@dataclass(frozen=True)
class TrainConfig:
    """Training loop settings."""

    SECTION: ClassVar[str] = "train"

    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    batch_size: int = 6  # code: 6 frames per GPU (x 8 GPUs)
    epochs: int = 6  # paper
    seed: int = 0
    # Mixed precision (fp16 autocast + grad scaler) on CUDA; ignored on CPU. Code: off, the
    # paper's numbers were trained in fp32 (EFG efg/config/default.yaml:49-50).
    amp: bool = False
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

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)



@dataclass(frozen=True)
class PredictConfig:
    """What ``conquer predict`` writes per frame: the union of the ``top_n`` best (query,
    class) pairs and every pair scoring at least ``score_floor``, so that both of eval's
    selections (top-N, score threshold) come from one file (both values go into its metadata)."""

    SECTION: ClassVar[str] = "predict"

    # Voxel-DETR (paper): the 300 best pairs per frame, as Deformable DETR's post-process.
    top_n: int = 300
    # ConQueR (paper; code: voxel_detr.py:263 keeps every pair with sigmoid score >= 0.1).
    score_floor: float = 0.1
    # What is kept of those two. "union" (ours): both, so that one file serves either of
    # eval's selections. "top_n" (the released Voxel-DETR, vd/voxel_detr.py:184): the top_n
    # best only; "score_floor" (the released ConQueR, voxel_detr.py:263): the pairs scoring
    # >= score_floor only. A file then serves only its own selection (eval says so).
    keep: Literal["union", "top_n", "score_floor"] = "union"
    # Frames per forward pass (memory only; the predictions do not depend on it).
    batch_size: int = 4

    def __post_init__(self) -> None:
        check_choices(self, self.SECTION)
        if self.top_n < 1:
            raise ConfigError(f"predict.top_n: must be >= 1, got {self.top_n}")
        if not 0.0 <= self.score_floor <= 1.0:
            raise ConfigError(f"predict.score_floor: must be in [0, 1], got {self.score_floor}")
        if self.batch_size < 1:
            raise ConfigError(f"predict.batch_size: must be >= 1, got {self.batch_size}")

    def held(self, top_n: int, score_floor: float) -> tuple[int, float]:
        """The (top_n, score_floor) a prediction file holds under ``keep``: a rule that is off is
        top 0 (no top-N) or floor 1.0 (only pairs scoring 1.0, the sigmoid's end)."""
        if self.keep == "top_n":
            return top_n, 1.0
        if self.keep == "score_floor":
            return 0, score_floor
        return top_n, score_floor
