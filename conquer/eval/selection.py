"""Eval's selection settings, and which selections a prediction file can serve exactly.

Light on purpose (no scipy / pyarrow): the CLI reads its option defaults from here.

``conquer predict`` keeps per frame the union of the ``top_n`` best (query, class) pairs
and every pair scoring at least ``score_floor`` (:class:`conquer.config.PredictConfig`),
and records both, with the number of pairs per frame, in the file's metadata
(:class:`conquer.box_table.PredictionSource`). The pairs it leaves out all score below the
floor and below every kept pair of their frame, so a selection is exact from the file when
its lowest score threshold is at least the floor, or when it keeps at most ``top_n`` per frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, get_args

import numpy as np

from conquer.classes import CLASS_SHORT
from conquer.errors import ConquerError, DataError

if TYPE_CHECKING:
    from conquer.box_table import PredictionSource

NmsMode = Literal["bev", "3d"]
MetricsBackend = Literal["ours", "official"]
NMS_MODES: tuple[str, ...] = get_args(NmsMode)
METRICS_BACKENDS: tuple[str, ...] = get_args(MetricsBackend)


class SelectionError(ConquerError):
    """An :class:`EvalConfig` field outside its choices: ``field`` names it, ``reason`` says why."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def _check_choice(field: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise SelectionError(field, f"must be {' or '.join(choices)}, got {value!r}")


@dataclass(frozen=True)
class Selection:
    """What an evaluated variant keeps: the one value eval's config, predict's coverage rule,
    metrics.json (``meta.selection``) and the report share. Applied in this order: score
    threshold, per-class NMS, top-N per frame, then the range cut of predictions and GT alike.
    0 / ``()`` = not applied. Two selections are equal when every setting that changes their
    numbers is (the NMS settings count only with NMS classes: without, they hold the defaults)."""

    # Paper: predictions with score >= 0.1 (ConQueR's final selection).
    score_threshold: float = 0.1
    # Paper appendix: NMS score 0.1, IoU 0.7; BEV IoU as CenterPoint / OpenPCDet mean it.
    nms_classes: tuple[str, ...] = ()
    nms_iou_threshold: float = 0.7
    nms_score_threshold: float = 0.1
    nms_mode: NmsMode = "bev"
    # Top-N predictions per frame (Voxel-DETR's 300), 0 = off.
    top_n: int = 0
    # Ground truth and predictions kept only within this BEV distance of the vehicle (m);
    # 0 = all (the WOD metric counts every labelled object). The released code's eval keeps
    # norm(x, y) < 100 + 0.5 (datasets/utils/waymo_eval.py:203-212, 236-260): 100.5.
    max_range: float = 0.0

    def __post_init__(self) -> None:
        if self.max_range < 0:
            raise SelectionError("max_range", f"must be >= 0 (0: no range cut), got {self.max_range:g}")
        _check_choice("nms_mode", self.nms_mode, NMS_MODES)
        unknown = [c for c in self.nms_classes if c not in CLASS_SHORT]
        if unknown:
            raise SelectionError("nms_classes", f"unknown class {unknown[0]!r} (use {', '.join(CLASS_SHORT)})")
        if not self.nms_classes:  # the NMS settings mean nothing without NMS: one value for "no NMS"
            for name in ("nms_iou_threshold", "nms_score_threshold", "nms_mode"):
                object.__setattr__(self, name, getattr(Selection, name))

    # -- the twins eval writes ----------------------------------------------------------------
    def without_nms(self) -> Selection:
        """The same selection without its NMS (eval writes it beside every NMS variant)."""
        return dataclasses.replace(self, nms_classes=())

    def with_nms(self, classes: tuple[str, ...]) -> Selection:
        """This selection followed by NMS on ``classes`` at the default NMS settings."""
        return dataclasses.replace(self, nms_classes=classes, nms_iou_threshold=Selection.nms_iou_threshold,
                                   nms_score_threshold=Selection.nms_score_threshold, nms_mode=Selection.nms_mode)

    # -- metrics.json ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """metrics.json's ``meta.selection`` (settings not applied as None)."""
        nms = bool(self.nms_classes)
        return {
            "score_threshold": self.score_threshold,
            "nms_classes": list(self.nms_classes),
            "nms_iou_threshold": self.nms_iou_threshold if nms else None,
            "nms_score_threshold": self.nms_score_threshold if nms else None,
            "nms_mode": self.nms_mode if nms else None,
            "top_n": self.top_n or None,
            "max_range": self.max_range or None,
            "order": "score threshold -> NMS -> top-N",
        }

    @staticmethod
    def from_dict(d: dict) -> Selection:
        """From metrics.json's ``meta.selection``; metrics of older versions without the NMS
        settings read as the defaults they ran with."""
        nms = tuple(d.get("nms_classes") or ())
        settings = {k: d[k] for k in ("nms_iou_threshold", "nms_score_threshold", "nms_mode")
                    if nms and d.get(k) is not None}
        return Selection(score_threshold=d.get("score_threshold") or 0.0, nms_classes=nms,
                         top_n=d.get("top_n") or 0, max_range=d.get("max_range") or 0.0, **settings)

    # -- names ----------------------------------------------------------------------------------
    def variant_name(self) -> str:
        """Folder name of this selection, e.g. ``score0.1``, ``score0.1+nms-ped-cyc-score0.1``,
        ``nms-ped-cyc-score0.1+top300``, ``top300``: every setting that changes what is kept."""
        parts = []
        if self.score_threshold > 0:
            parts.append(f"score{self.score_threshold:g}")
        if self.nms_classes:
            parts.append("-".join(("nms", *self.nms_classes, *self._nms_settings("score{:g}", "iou{:g}", "3d"))))
        if self.top_n:
            parts.append(f"top{self.top_n}")
        if self.max_range:
            parts.append(f"within{self.max_range:g}m")
        return "+".join(parts) or "all"

    def nms_label(self) -> str:
        """``NMS ped,cyc at score >= 0.1`` (the IoU and ``3D`` named where they are not the defaults);
        "" without NMS."""
        if not self.nms_classes:
            return ""
        return f"NMS {','.join(self.nms_classes)} at " + ", ".join(
            self._nms_settings("score >= {:g}", "IoU {:g}", "3D IoU"))

    def base_label(self) -> str:
        """``top-300`` / ``score >= 0.1`` / ``score >= 0.2, top-300`` / ``all`` (without the NMS
        part), ``, within 100.5 m`` after it where the boxes were cut by range."""
        parts = ([f"score >= {self.score_threshold:g}"] if self.score_threshold else []) + (
            [f"top-{self.top_n}"] if self.top_n else []) + ([f"within {self.max_range:g} m"] if self.max_range else [])
        return ", ".join(parts) or "all"

    def label(self) -> str:
        """``score >= 0.1 + NMS ped,cyc at score >= 0.1`` etc.: for printing only."""
        return self.base_label() + (f" + {self.nms_label()}" if self.nms_classes else "")

    def _nms_settings(self, score: str, iou: str, mode_3d: str) -> list[str]:
        # The pre-NMS score always: it is what turns top-300 into ~100 per scene. The IoU and the
        # mode only where they differ from the paper's, so the usual names stay short.
        out = [score.format(self.nms_score_threshold)]
        if self.nms_iou_threshold != Selection.nms_iou_threshold:
            out.append(iou.format(self.nms_iou_threshold))
        if self.nms_mode != Selection.nms_mode:
            out.append(mode_3d)
        return out

    def lowest_threshold(self) -> float:
        """The lowest score any class can be selected with (NMS classes also need the NMS score)."""
        nms = max(self.score_threshold, self.nms_score_threshold)
        return min(nms if c in self.nms_classes else self.score_threshold for c in CLASS_SHORT)


#: The selections the paper reports: Voxel-DETR's top-300, ConQueR's score >= 0.1, and the
#: best model's NMS on pedestrians and cyclists after it.
TOP_300 = Selection(score_threshold=0.0, top_n=300)
SCORE_01 = Selection(score_threshold=0.1)
SCORE_01_NMS_PED_CYC = SCORE_01.with_nms(("ped", "cyc"))


@dataclass(frozen=True)
class EvalConfig:
    """An eval: its :class:`Selection` and the metric's settings (defaults: the WOD metric)."""

    selection: Selection = field(default_factory=Selection)
    # WOD: Vehicle 0.7, Pedestrian 0.5, Cyclist 0.5 (3D IoU).
    iou_thresholds: tuple[float, float, float] = (0.7, 0.5, 0.5)
    # WOD range breakdown shard edges (m, 3D distance from the vehicle origin).
    range_edges: tuple[float, ...] = (30.0, 50.0)
    # An FP is a duplicate when it overlaps (IoU >= this) a GT another prediction matched.
    duplicate_iou: float = 0.5
    # "ours" or "official" (the WOD op in the reference environment, for leaderboard-identical AP/APH).
    metrics_backend: MetricsBackend = "ours"

    def __post_init__(self) -> None:
        _check_choice("metrics_backend", self.metrics_backend, METRICS_BACKENDS)

    def selecting(self, selection: Selection) -> EvalConfig:
        """This eval with another selection (e.g. the no-NMS twin)."""
        return dataclasses.replace(self, selection=selection)


def parse_nms_classes(value: str | None) -> tuple[str, ...]:
    """``"ped,cyc"`` -> ``("ped", "cyc")``; names veh, ped, cyc, all, none."""
    if value is None or value.strip().lower() in ("", "none"):
        return ()
    names = [v.strip().lower() for v in value.split(",") if v.strip()]
    if names == ["all"]:
        return CLASS_SHORT
    bad = [n for n in names if n not in CLASS_SHORT]
    if bad:
        raise ConquerError(f"--nms: unknown class {bad[0]!r} (use veh, ped, cyc, all or none)")
    return tuple(c for c in CLASS_SHORT if c in names)


def floor_covers(threshold: float, score_floor: float) -> bool:
    """Whether every pair scoring >= ``threshold`` is also >= ``score_floor``; compared as
    float32, the dtype the scores are stored in (so 0.1 covers 0.1)."""
    return bool(np.float32(threshold) >= np.float32(score_floor))


def source_covers(source: PredictionSource, cfg: Selection) -> tuple[bool, bool]:
    """(every pair above the selection's lowest threshold is in the file, its top-N is within the file's)."""
    by_floor = source.holds_all_pairs() or floor_covers(cfg.lowest_threshold(), source.score_floor)
    by_top = 0 < cfg.top_n <= source.top_n
    return by_floor, by_top


def check_servable(cfg: Selection, source: PredictionSource | None, path: str | Path) -> None:
    """Refuse a selection that would need pairs the file does not hold (it would be silently incomplete)."""
    if source is None:
        return
    by_floor, by_top = source_covers(source, cfg)
    if by_floor or by_top:
        return
    held = (f"the file holds per frame the top {source.top_n} (query, class) pairs and every pair scoring "
            f">= {source.score_floor:g} (predict.top_n / predict.score_floor)")
    if cfg.top_n:
        what = f"--top-n {cfg.top_n} above the file's {source.top_n} with scores down to {cfg.lowest_threshold():g}"
        fix = f"use --top-n <= {source.top_n} or --score-threshold >= {source.score_floor:g}"
    else:
        what = f"score threshold {cfg.lowest_threshold():g} below the file's floor {source.score_floor:g}"
        fix = f"use --score-threshold >= {source.score_floor:g} or --top-n <= {source.top_n}"
    raise DataError(f"cannot evaluate {what}: {held}; {fix}, or predict again with a larger "
                    f"predict.top_n / lower predict.score_floor", path)


def covering_source(cfg: Selection, top_n: int, score_floor: float) -> tuple[int, float]:
    """The smallest widening of (top_n, score_floor) from which ``cfg`` and its no-NMS twin
    (eval writes both) are served: eval --checkpoint predicts with it. A top-N selection
    raises N, otherwise the floor drops to the threshold."""
    cfg = cfg.without_nms()  # the twin needs at least what cfg needs
    if floor_covers(cfg.lowest_threshold(), score_floor) or 0 < cfg.top_n <= top_n:
        return top_n, score_floor
    if cfg.top_n:
        return cfg.top_n, score_floor
    return top_n, cfg.lowest_threshold()
