"""What an evaluated variant kept, as a value: the report matches selections by it, and
prints its label only.

Two variants are the same selection when every setting that changes their numbers is equal:
the top-N, the score threshold, the range cut, and the NMS (classes, its score floor, IoU and mode). A
label can hide a setting (``top-300`` says nothing of a score threshold under it) and can
round one (``score >= 0.1`` for 0.1 and 0.10001); the value does neither.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from conquer.eval.selection import EvalConfig


@dataclass(frozen=True)
class Selection:
    """One variant's selection (``None`` / ``()``: not applied)."""

    top_n: int | None = None
    score_threshold: float | None = None
    nms: tuple[str, ...] = ()
    nms_score_threshold: float | None = None
    nms_iou_threshold: float | None = None
    nms_mode: str | None = None
    max_range: float | None = None

    @classmethod
    def of(cls, selection: dict) -> Selection:
        """From ``metrics.json``'s ``meta.selection``; metrics of older versions without the
        NMS settings read as the defaults they ran with."""
        nms = tuple(selection.get("nms_classes") or ())
        defaults = EvalConfig()
        return cls(
            top_n=selection.get("top_n") or None,
            score_threshold=selection.get("score_threshold") or None,
            nms=nms,
            nms_score_threshold=selection.get("nms_score_threshold", defaults.nms_score_threshold) if nms else None,
            nms_iou_threshold=selection.get("nms_iou_threshold", defaults.nms_iou_threshold) if nms else None,
            nms_mode=selection.get("nms_mode", defaults.nms_mode) if nms else None,
            max_range=selection.get("max_range") or None,
        )

    @classmethod
    def with_nms(cls, base: Selection, classes: tuple[str, ...]) -> Selection:
        """``base`` followed by NMS on ``classes`` at eval's default NMS settings."""
        d = EvalConfig()
        return replace(base, nms=classes, nms_score_threshold=d.nms_score_threshold,
                       nms_iou_threshold=d.nms_iou_threshold, nms_mode=d.nms_mode)

    def without_nms(self) -> Selection:
        return replace(self, nms=(), nms_score_threshold=None, nms_iou_threshold=None, nms_mode=None)

    @property
    def base_label(self) -> str:
        """``top-300`` / ``score >= 0.1`` / ``score >= 0.2, top-300`` / ``all`` (without the NMS part),
        ``, within 100.5 m`` after it where the boxes were cut by range."""
        parts = ([f"score >= {self.score_threshold:g}"] if self.score_threshold else []) + (
            [f"top-{self.top_n}"] if self.top_n else []) + ([f"within {self.max_range:g} m"] if self.max_range else [])
        return ", ".join(parts) or "all"

    @property
    def nms_label(self) -> str:
        """``NMS ped,cyc at score >= 0.1`` (the IoU / mode where not the defaults), "" without NMS."""
        if not self.nms:
            return ""
        return replace(EvalConfig(), nms_classes=self.nms, nms_score_threshold=self.nms_score_threshold,
                       nms_iou_threshold=self.nms_iou_threshold, nms_mode=self.nms_mode).nms_label()

    @property
    def label(self) -> str:
        """``score >= 0.1 + NMS ped,cyc at score >= 0.1`` etc.: for printing only."""
        return self.base_label + (f" + {self.nms_label}" if self.nms else "")


#: The selections the paper reports: Voxel-DETR's top-300, ConQueR's score >= 0.1, and the
#: best model's NMS on pedestrians and cyclists after it.
TOP_300 = Selection(top_n=300)
SCORE_01 = Selection(score_threshold=0.1)
SCORE_01_NMS_PED_CYC = Selection.with_nms(SCORE_01, ("ped", "cyc"))
