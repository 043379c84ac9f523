"""`conquer eval`: select, score and write the variant folders of a prediction file.

The inputs are box tables (:mod:`conquer.box_table`: predictions of any detector, ground
truth from a prepared cache split or a parquet), read by :mod:`conquer.eval.loading`.

Selection, always in this order: score threshold -> per-class NMS -> top-N per frame.
A file of ``conquer predict`` records in its metadata what it kept per frame (top N pairs
and every pair above a score floor, see :mod:`conquer.eval.selection`); a selection that
would need pairs it left out is refused.
Each variant folder holds ``metrics.json``, ``pr.parquet``, ``predictions.parquet``
(the selected predictions with their outcome: TP, FP or duplicate FP, matched GT id, IoU)
and ``segment_counts.parquet`` (the counts behind every figure, per segment: a bootstrap
resample's figures are sums of them, see :mod:`conquer.eval.segment_counts`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from conquer.box_table import (
    PredictionSource,
)
from conquer.classes import CLASS_NAMES, CLASS_SHORT, CLASS_TYPES
from conquer.errors import ConquerError
from conquer.eval.average_precision import LEVELS, ClassCounts, average_precision, mean_present, precision_recall
from conquer.eval.blocks import map_blocks
from conquer.eval.input_files import prediction_files
from conquer.eval.input_notes import ground_truth_counts, nothing_selected_note
from conquer.eval.loading import (
    Boxes,
    prediction_origin,
    prediction_source,
    read_inputs,
)
from conquer.eval.memory import release_freed_memory
from conquer.eval.objects_input import FrameList
from conquer.eval.outcomes import DUPLICATE_FP, FP, TP
from conquer.eval.segment_counts import build_segment_counts, segment_groups
from conquer.eval.selection import EvalConfig, Selection, check_servable, source_covers
from conquer.eval.variant_folder import (
    Outcomes,
    PRCurve,
    VariantResult,
    pr_table,
    remove_stale_variants,
    selected_table,
    selection_meta,
    stale_note,
    write_variant,
)
from conquer.eval.wod_metrics import Matching, class_counts, subset_counts

_OFFICIAL_NAMES = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST"}


@dataclass
class ClassMatch:
    """One class's matching within a pair of box sets."""

    pred_index: np.ndarray  # [n] rows of the class's predictions in the prediction set
    gt_index: np.ndarray  # [m] rows of its GTs with points in the GT set
    matching: Matching  # its counts are per segment for the full sets (see _ap_block)


@dataclass
class Collected:
    """What scoring the full sets keeps for the rest of a variant: each class's matching (by WOD
    type code), reused by the range breakdown and the outcomes, and the P/R curves."""

    matches: dict[int, ClassMatch] = field(default_factory=dict)
    curves: list[PRCurve] = field(default_factory=list)


@dataclass
class FrameGroups:
    """A group (segment) code per frame [F] and the number of groups."""

    of_frame: np.ndarray
    count: int


def select(pred: Boxes, cfg: Selection) -> Boxes:
    """Score threshold -> per-class NMS -> top-N per frame (the range cut is :func:`within_range`'s)."""
    keep = pred.score >= np.float32(cfg.score_threshold)
    sel = pred.take(keep)
    if cfg.nms_classes:
        from conquer.ops.nms import rotated_nms

        nms_types = [CLASS_TYPES[CLASS_SHORT.index(c)] for c in cfg.nms_classes]
        in_nms = np.isin(sel.label, nms_types)
        keep = ~in_nms | (sel.score >= np.float32(cfg.nms_score_threshold))
        sel = sel.take(keep)
        in_nms = np.isin(sel.label, nms_types)
        idx = np.flatnonzero(in_nms)
        if len(idx):
            group = sel.frame[idx] * 8 + sel.label[idx]
            kept = rotated_nms(sel.box[idx].astype(np.float64), sel.score[idx], group, cfg.nms_iou_threshold,
                               cfg.nms_mode)
            keep = np.ones(len(sel.frame), dtype=bool)
            keep[idx[~kept]] = False
            sel = sel.take(keep)
    if cfg.top_n:
        order = np.lexsort((-sel.score.astype(np.float64), sel.frame))
        f = sel.frame[order]
        starts = np.r_[0, np.flatnonzero(f[1:] != f[:-1]) + 1]
        rank = np.arange(len(f)) - np.repeat(starts, np.diff(np.r_[starts, len(f)]))
        keep = np.zeros(len(f), dtype=bool)
        keep[order[rank < cfg.top_n]] = True
        sel = sel.take(keep)
    return sel


def _range_of(box: np.ndarray, edges: tuple[float, ...]) -> np.ndarray:
    """Each box's range shard [N]: its centre's 3D distance among ``edges`` (``np.linalg.norm``'s value, in
    column passes: ~4x faster on [N, 7] rows)."""
    x, y, z = (box[:, k].astype(np.float64) for k in range(3))
    return np.searchsorted(np.asarray(edges), np.sqrt(x * x + y * y + z * z), side="right")


def _set_means(level_block: dict) -> None:
    """A level's mAP / mAPH: the means over the classes with GTs at that level."""
    for key, metric in (("mAP", "AP"), ("mAPH", "APH")):
        level_block[key] = mean_present(None if level_block[n] is None else level_block[n][metric] for n in CLASS_NAMES)


def _class_block(out: dict, name: str, counts: ClassCounts, collect: Collected | None = None) -> None:
    """One class's AP / APH at each level into an AP block ``out`` (None without GTs at a level)."""
    for L in LEVELS:
        block = out[f"LEVEL_{L}"]
        if counts.num_gt[L] == 0:
            block[name] = None
            continue
        p, ph, r = precision_recall(counts, L)
        block[name] = {"AP": average_precision(p, r), "APH": average_precision(ph, r), "num_gt": counts.num_gt[L]}
        if collect is not None:
            collect.curves.append(PRCurve(name, L, p, ph, r))


def _ap_block(pred: Boxes, gt: Boxes, cfg: EvalConfig, collect: Collected | None = None,
              frame_group: FrameGroups | None = None) -> dict:
    """{level: {class: {AP, APH} | None, mAP, mAPH}} for one pair of box sets.

    ``collect`` keeps each class's matching and P/R curves. ``frame_group`` keeps the counts per
    group (segment) in the collected matchings; the metrics are those of their sum.
    """
    out = {f"LEVEL_{L}": {} for L in LEVELS}
    has_points = gt.num_points > 0

    def match(ci: int) -> tuple[np.ndarray, np.ndarray, Matching]:
        code = CLASS_TYPES[ci]
        pm = pred.label == code
        gm = has_points & (gt.label == code)
        groups = None
        if frame_group is not None:
            groups = (frame_group.of_frame[pred.frame[pm]], frame_group.of_frame[gt.frame[gm]], frame_group.count)
        matching = class_counts(
            pred.box[pm], pred.score[pm], pred.frame[pm], gt.box[gm], gt.frame[gm], gt.level[gm],
            cfg.iou_thresholds[ci], min_iou_of_interest=cfg.duplicate_iou, groups=groups,
        )
        return pm, gm, matching

    # The classes on threads (numpy releases the GIL), their results taken in class order.
    for name, code, (pm, gm, matching) in zip(CLASS_NAMES, CLASS_TYPES, map_blocks(match, range(len(CLASS_TYPES)))):
        _class_block(out, name, matching.counts.total(), collect)
        if collect is not None:
            collect.matches[code] = ClassMatch(np.flatnonzero(pm), np.flatnonzero(gm), matching)
    for L in LEVELS:
        _set_means(out[f"LEVEL_{L}"])
    return out


def _range_breakdown(pred: Boxes, gt: Boxes, cfg: EvalConfig, collect: Collected) -> dict:
    """{shard name: AP block}: GTs and predictions each by their own distance.

    A shard is matched on the pairs whose two boxes lie in it. The shards' pairs are disjoint, so one
    matching of the pairs within a shard, counted per shard, gives every shard's counts at once; it is
    the full matching's but for the components with a pair across shards (:func:`subset_counts`).
    """
    pr_shard, gt_shard = _range_of(pred.box, cfg.range_edges), _range_of(gt.box, cfg.range_edges)
    edges = (0.0, *cfg.range_edges, math.inf)
    names = [f"[{edges[s]:g}, {edges[s + 1]:g})" if math.isfinite(edges[s + 1]) else f"[{edges[s]:g}, +inf)"
             for s in range(len(edges) - 1)]

    def shard_counts(ci: int) -> ClassCounts:
        full = collect.matches[CLASS_TYPES[ci]]
        p, g = full.pred_index, full.gt_index
        return subset_counts(full.matching, pred.score[p], pr_shard[p], gt_shard[g], len(names), gt.level[g])

    out = {name: {f"LEVEL_{L}": {} for L in LEVELS} for name in names}
    for name, counts in zip(CLASS_NAMES, map_blocks(shard_counts, range(len(CLASS_TYPES)))):
        for s, shard in enumerate(names):
            _class_block(out[shard], name, counts.group(s))
    for block in out.values():
        for L in LEVELS:
            _set_means(block[f"LEVEL_{L}"])
    return out


def _patch_official(block: dict, official: dict, key) -> None:
    """Replace one AP block's AP / APH by the official op's, ``key(WOD class name, level)`` naming them."""
    for L in LEVELS:
        level_block = block[f"LEVEL_{L}"]
        for name in CLASS_NAMES:
            if level_block[name] is not None:
                level_block[name].update(official[key(_OFFICIAL_NAMES[name], L)])
        _set_means(level_block)


def _use_official_ap(pred: Boxes, gt: Boxes, metrics: dict) -> None:
    """Replace AP / APH (main table and range breakdown) by the official op's numbers."""
    from conquer.eval.official_backend import official_metrics

    keep = gt.num_points > 0
    off = official_metrics({
        "pd_box": pred.box, "pd_type": pred.label, "pd_score": pred.score, "pd_frame": pred.frame,
        "gt_box": gt.box[keep], "gt_type": gt.label[keep], "gt_frame": gt.frame[keep],
        "gt_level": gt.level[keep],
    })
    _patch_official(metrics, off, lambda n, L: f"OBJECT_TYPE_TYPE_{n}_LEVEL_{L}")
    for shard, block in metrics["range"].items():
        _patch_official(block, off, lambda n, L, s=shard: f"RANGE_TYPE_{n}_{s}_LEVEL_{L}")


def _outcomes(pred: Boxes, gt: Boxes, matches: dict[int, ClassMatch], cfg: EvalConfig) -> Outcomes:
    """Each selected prediction's outcome, matched GT id and IoU, from the matching at the lowest cutoff."""
    n = len(pred.frame)
    outcome = np.full(n, FP, dtype=np.int8)
    matched = np.full(n, -1, dtype=np.int64)  # the matched GT's row in ``gt``
    best_iou = np.zeros(n, dtype=np.float32)
    for cm in matches.values():
        pidx, gidx, mt = cm.pred_index, cm.gt_index, cm.matching
        m = mt.pd_match
        best_iou[pidx] = mt.pd_iou
        hit = m >= 0
        outcome[pidx[hit]] = TP
        matched[pidx[hit]] = gidx[m[hit]]
        # Duplicate FP: overlaps (IoU >= duplicate_iou) a GT that another prediction matched.
        taken = np.zeros(len(gidx), dtype=bool)
        taken[m[hit]] = True
        best_gt = mt.pd_best_gt
        dup = (~hit) & (best_gt >= 0) & (mt.pd_iou >= np.float32(cfg.duplicate_iou))
        dup[dup] = taken[best_gt[dup]]
        outcome[pidx[dup]] = DUPLICATE_FP
    matched_id = gt.ids.take(pa.array(np.maximum(matched, 0), mask=matched < 0)) if len(gt.ids) else (
        pa.nulls(n, pa.string()))
    return Outcomes(outcome=outcome, matched_gt_id=matched_id, iou=best_iou)


def _sparsity(pred: Boxes, outcome: np.ndarray, num_frames: int) -> dict:
    per_frame = np.bincount(pred.frame, minlength=num_frames) if num_frames else np.zeros(0)
    out = {
        "frames": num_frames,
        "predictions": int(len(pred.frame)),
        "predictions_per_scene_mean": float(per_frame.mean()) if num_frames else 0.0,
        "predictions_per_scene_median": float(np.median(per_frame)) if num_frames else 0.0,
        "false_positives": {},
        "duplicate_false_positives": {},
    }
    fp = (outcome == FP) | (outcome == DUPLICATE_FP)
    dup = outcome == DUPLICATE_FP
    for name, code in zip(CLASS_NAMES, CLASS_TYPES):
        c = pred.label == code
        out["false_positives"][name] = int((fp & c).sum())
        out["duplicate_false_positives"][name] = int((dup & c).sum())
    out["false_positives_per_scene"] = float(fp.sum() / num_frames) if num_frames else 0.0
    out["duplicate_false_positives_per_scene"] = float(dup.sum() / num_frames) if num_frames else 0.0
    return out


def evaluate_variant(pred_all: Boxes, gt: Boxes, frame_ids: list[str], cfg: EvalConfig,
                     meta: dict) -> VariantResult:
    """Metrics dict, P/R table, annotated selected predictions and per-segment counts of one selection."""
    pred = select(pred_all, cfg.selection)
    collect = Collected()
    frame_segment, segments = segment_groups(frame_ids)
    metrics = _ap_block(pred, gt, cfg, collect, frame_group=FrameGroups(frame_segment, len(segments)))
    release_freed_memory()
    metrics["range"] = _range_breakdown(pred, gt, cfg, collect)
    release_freed_memory()
    if cfg.metrics_backend == "official":
        _use_official_ap(pred, gt, metrics)
    outcomes = _outcomes(pred, gt, collect.matches, cfg)
    metrics["sparsity"] = _sparsity(pred, outcomes.outcome, len(frame_ids))
    by_segment = build_segment_counts(segments, frame_segment, pred.frame, pred.label, outcomes.outcome,
                                      {code: m.matching.counts for code, m in collect.matches.items()}, CLASS_TYPES)
    metrics["meta"] = selection_meta(cfg, meta)
    return VariantResult(metrics, pr_table(collect.curves), selected_table(pred, outcomes, frame_ids), by_segment)


def frames_maybe_short(pred_all: Boxes, selected: pa.Table, frames: FrameList, cfg: Selection,
                       source: PredictionSource | None) -> int:
    """Frames where a top-N after NMS could differ from the one over all pairs: NMS left fewer
    than N, the threshold admits pairs below the floor, and the file lacks some of the frame's pairs."""
    if source is None or not (cfg.nms_classes and cfg.top_n) or source_covers(source, cfg)[0]:
        return 0
    n = len(frames.ids)
    kept = np.bincount(frames.codes(selected.column("frame_id")), minlength=n)
    held = np.bincount(pred_all.frame, minlength=n)
    return int(((kept < cfg.top_n) & (held < source.pairs_per_frame)).sum())


@dataclass
class EvalResult:
    variants: dict[str, dict] = field(default_factory=dict)  # variant name -> metrics
    dropped_extra: int = 0
    notes: list[str] = field(default_factory=list)  # caveats for the user, one line each
    ground_truth: dict = field(default_factory=dict)  # GT boxes and those excluded for zero points
    removed: list[str] = field(default_factory=list)  # stale variant folders of an earlier call, removed


def within_range(boxes: Boxes, max_range: float) -> Boxes:
    """The boxes within ``max_range`` m (BEV) of the vehicle; all for 0 (the released code's eval
    cuts ground truth and predictions alike)."""
    return boxes.take(np.hypot(boxes.box[:, 0], boxes.box[:, 1]) < max_range) if max_range else boxes


def run_eval(
    predictions: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    cfg: EvalConfig,
    cache: str | Path | None = None,
    ground_truth: str | Path | None = None,
    allow_extra_frames: bool = False,
    meta: dict | None = None,
) -> EvalResult:
    """Evaluate predictions (a box table, or WOD Objects files / folders of them); writes
    ``out_dir/<variant>/`` for the selection and its no-NMS twin, and removes the variant folders of
    an earlier call there that this one does not write.

    ``meta`` goes into every metrics.json's ``meta``; the checkpoint a ``conquer predict``
    file records is copied there too, unless ``meta`` names one.
    """
    if (cache is None) == (ground_truth is None):
        raise ConquerError("give exactly one of --cache or --ground-truth")
    paths = [predictions] if isinstance(predictions, (str, Path)) else list(predictions)
    kind, files = prediction_files([Path(p) for p in paths])
    sel = cfg.selection
    variants = [sel.without_nms(), sel] if sel.nms_classes else [sel]
    # Refuse a selection the file cannot serve before reading anything else.
    source, origin = (prediction_source(files[0]), prediction_origin(files[0])) if kind == "parquet" else (None, None)
    for v in variants:
        check_servable(v, source, files[0])
    inputs = read_inputs(kind, files, cache, ground_truth, allow_extra_frames)
    truth, gt, pred, dropped, input_notes = inputs.truth, inputs.gt, inputs.pred, inputs.dropped, inputs.notes
    release_freed_memory()  # the tables read are gone: ~200 MB at WOD-val scale
    frame_ids = truth.frames.ids  # with an Objects ground truth, the predictions' frames joined it
    gt, pred = within_range(gt, sel.max_range), within_range(pred, sel.max_range)
    base_meta = {
        "predictions": str(paths[0]) if len(paths) == 1 else [str(p) for p in paths],
        "predictions_sha256": inputs.predictions_sha256, "ground_truth": truth.source, "frames": len(frame_ids),
        "dropped_extra_frame_predictions": dropped,
        "prediction_source": None if source is None else dataclasses.asdict(source),
        "ground_truth_boxes": ground_truth_counts(gt), **({} if origin is None else origin.as_meta()), **(meta or {}),
    }
    result = EvalResult(dropped_extra=dropped, ground_truth=base_meta["ground_truth_boxes"], notes=input_notes)
    empty = nothing_selected_note(pred.score, sel.score_threshold)
    if empty:
        result.notes.append(empty)
    for v in variants:
        variant = evaluate_variant(pred, gt, frame_ids, cfg.selecting(v), base_meta)
        short = frames_maybe_short(pred, variant.predictions, truth.frames, v, source)
        variant.metrics["meta"]["selection"]["frames_maybe_short_of_top_n"] = short
        if short:
            result.notes.append(
                f"{v.variant_name()}: in {short} frame(s) NMS left fewer than {v.top_n} predictions, and pairs "
                f"below the file's floor {source.score_floor:g} that the file left out could have filled them")
        write_variant(Path(out_dir) / v.variant_name(), variant)
        result.variants[v.variant_name()] = variant.metrics
    # Only once every variant is written: a failed call leaves the earlier one whole.
    result.removed, kept = remove_stale_variants(Path(out_dir), result.variants)
    if result.removed:
        result.notes.append(stale_note(result.removed, kept))
    return result
