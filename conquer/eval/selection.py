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
from dataclasses import dataclass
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
class EvalConfig:
    """Metric and selection settings (defaults: the WOD metric and the paper's appendix NMS)."""

    # WOD: Vehicle 0.7, Pedestrian 0.5, Cyclist 0.5 (3D IoU).
    iou_thresholds: tuple[float, float, float] = (0.7, 0.5, 0.5)
    # WOD range breakdown shard edges (m, 3D distance from the vehicle origin).
    range_edges: tuple[float, ...] = (30.0, 50.0)
    # Paper: predictions with score >= 0.1 (ConQueR's final selection).
    score_threshold: float = 0.1
    # Paper appendix: NMS score 0.1, IoU 0.7; BEV IoU as CenterPoint / OpenPCDet mean it.
    nms_classes: tuple[str, ...] = ()
    nms_iou_threshold: float = 0.7
    nms_score_threshold: float = 0.1
    nms_mode: NmsMode = "bev"
    # Top-N predictions per frame (Voxel-DETR's 300), 0 = off.
    top_n: int = 0
    # An FP is a duplicate when it overlaps (IoU >= this) a GT another prediction matched.
    duplicate_iou: float = 0.5
    # "ours" or "official" (the WOD op in the reference environment, for leaderboard-identical AP/APH).
    metrics_backend: MetricsBackend = "ours"
    # Ground truth and predictions kept only within this BEV distance of the vehicle (m);
    # 0 = all (the WOD metric counts every labelled object). The released code's eval keeps
    # norm(x, y) < 100 + 0.5 (datasets/utils/waymo_eval.py:203-212, 236-260): 100.5.
    max_range: float = 0.0

    def __post_init__(self) -> None:
        if self.max_range < 0:
            raise SelectionError("max_range", f"must be >= 0 (0: no range cut), got {self.max_range:g}")
        _check_choice("metrics_backend", self.metrics_backend, METRICS_BACKENDS)
        _check_choice("nms_mode", self.nms_mode, NMS_MODES)
        unknown = [c for c in self.nms_classes if c not in CLASS_SHORT]
        if unknown:
            raise SelectionError("nms_classes", f"unknown class {unknown[0]!r} (use {', '.join(CLASS_SHORT)})")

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

    def _nms_settings(self, score: str, iou: str, mode_3d: str) -> list[str]:
        # The pre-NMS score always: it is what turns top-300 into ~100 per scene. The IoU and the
        # mode only where they differ from the paper's, so the usual names stay short.
        out = [score.format(self.nms_score_threshold)]
        if self.nms_iou_threshold != EvalConfig.nms_iou_threshold:
            out.append(iou.format(self.nms_iou_threshold))
        if self.nms_mode != EvalConfig.nms_mode:
            out.append(mode_3d)
        return out

    def lowest_threshold(self) -> float:
        """The lowest score any class can be selected with (NMS classes also need the NMS score)."""
        nms = max(self.score_threshold, self.nms_score_threshold)
        return min(nms if c in self.nms_classes else self.score_threshold for c in CLASS_SHORT)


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


def source_covers(source: PredictionSource, cfg: EvalConfig) -> tuple[bool, bool]:
    """(every pair above the selection's lowest threshold is in the file, its top-N is within the file's)."""
    by_floor = source.holds_all_pairs() or floor_covers(cfg.lowest_threshold(), source.score_floor)
    by_top = 0 < cfg.top_n <= source.top_n
    return by_floor, by_top


def check_servable(cfg: EvalConfig, source: PredictionSource | None, path: str | Path) -> None:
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


def covering_source(cfg: EvalConfig, top_n: int, score_floor: float) -> tuple[int, float]:
    """The smallest widening of (top_n, score_floor) from which ``cfg`` and its no-NMS twin
    (eval writes both) are served: eval --checkpoint predicts with it. A top-N selection
    raises N, otherwise the floor drops to the threshold."""
    cfg = dataclasses.replace(cfg, nms_classes=())  # the twin needs at least what cfg needs
    if floor_covers(cfg.lowest_threshold(), score_floor) or 0 < cfg.top_n <= top_n:
        return top_n, score_floor
    if cfg.top_n:
        return cfg.top_n, score_floor
    return top_n, cfg.lowest_threshold()


def __getattr__(name: str):
    # The file format moved to conquer.box_table (pyarrow, which this module does not load);
    # its old names still resolve here, loaded on first use.
    if name in ("PREDICT_META", "PredictionSource"):
        from conquer import box_table

        return getattr(box_table, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
