"""`conquer eval`: load predictions and ground truth, select, score, write the variant folders.

Prediction parquet columns (any detector): ``frame_id`` (``<segment>/<timestamp>``),
``x, y, z, length, width, height, heading`` (vehicle frame, m / rad), ``score``,
``label`` (WOD type code 1 Vehicle, 2 Pedestrian, 4 Cyclist). Ground truth: a prepared
cache split, or a parquet with the same box columns plus ``num_points`` and the raw
``difficulty`` (optionally ``id``); frames without objects are listed in the file's
metadata key ``conquer.frame_ids`` (JSON), as :func:`write_ground_truth` writes it.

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
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from conquer import __version__
from conquer.classes import CLASS_NAMES, CLASS_SHORT, CLASS_TYPES
from conquer.errors import ConquerError, DataError
from conquer.eval.segment_counts import FILE_NAME as SEGMENT_COUNTS_FILE
from conquer.eval.segment_counts import SegmentCounts, build_segment_counts, segment_groups
from conquer.eval.selection import (
    EvalConfig,
    PredictionSource,
    check_servable,
)
from conquer.eval.wod_metrics import (
    LEVELS,
    SCORE_CUTOFFS,
    average_precision,
    class_counts,
    effective_level,
    precision_recall,
    subset_pairs,
)

BOX_COLUMNS = ("x", "y", "z", "length", "width", "height", "heading")
PRED_COLUMNS = ("frame_id", *BOX_COLUMNS, "score", "label")
GT_COLUMNS = ("frame_id", *BOX_COLUMNS, "label", "num_points", "difficulty")
FRAME_IDS_META = b"conquer.frame_ids"


@dataclass
class Boxes:
    """A flat set of boxes over frames (predictions or ground truth)."""

    frame: np.ndarray  # [N] int64 index into frame_ids
    box: np.ndarray  # [N, 7] float32
    label: np.ndarray  # [N] WOD type code
    score: np.ndarray | None = None  # [N] float32, predictions only
    num_points: np.ndarray | None = None
    difficulty: np.ndarray | None = None
    ids: np.ndarray | None = None

    def take(self, mask: np.ndarray) -> "Boxes":
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Boxes(**{k: (None if v is None else v[mask]) for k, v in values.items()})


def _read_parquet(path: Path, what: str) -> pa.Table:
    if not path.exists():
        raise ConquerError(f"{what} file not found: {path}")
    if path.is_file() and path.stat().st_size == 0:
        raise DataError(f"empty file (0 bytes), expected a parquet {what} table", path)
    try:
        return pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataError(f"not a readable parquet file ({str(exc).splitlines()[0]})", path) from None


def _check_columns(table: pa.Table, needed: tuple[str, ...], path: Path, what: str) -> None:
    missing = [c for c in needed if c not in table.column_names]
    if missing:
        raise DataError(f"{what} table lacks column(s) {', '.join(missing)} (needs {', '.join(needed)})", path)


def _finite(values: np.ndarray, name: str, path: Path, frame_ids) -> None:
    bad = ~np.isfinite(values).reshape(len(values), -1).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise DataError(f"{int(bad.sum())} row(s) with NaN/inf {name} (first: row {first}, frame {frame_ids[first]})", path)


def check_labels(label: np.ndarray, path: Path) -> None:
    """Prediction labels must be WOD type codes of the detected classes."""
    bad = ~np.isin(label, CLASS_TYPES)
    if bad.any():
        raise DataError(
            f"unknown label {label[bad][0].item()!r} in {int(bad.sum())} row(s) "
            f"(labels are WOD type codes: 1 Vehicle, 2 Pedestrian, 4 Cyclist)",
            path,
        )


def _box_array(table: pa.Table) -> np.ndarray:
    return np.stack([table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in BOX_COLUMNS], 1)


def _frame_codes(table: pa.Table, frame_index: dict[str, int]) -> np.ndarray:
    """frame_id column -> frame index per row (-1 for unknown frames), in Arrow's C++ kernels."""
    known = pa.array(list(frame_index), pa.string())
    codes = pc.index_in(table.column("frame_id").cast(pa.string()), value_set=known)
    order = np.asarray(list(frame_index.values()), dtype=np.int64)
    idx = codes.to_numpy(zero_copy_only=False)
    out = np.full(len(idx), -1, dtype=np.int64)
    ok = ~np.isnan(idx.astype(np.float64)) if idx.dtype.kind == "f" else np.ones(len(idx), bool)
    out[ok] = order[idx[ok].astype(np.int64)]
    return out


def load_predictions(path: str | Path, frame_index: dict[str, int], allow_extra_frames: bool) -> tuple[Boxes, int]:
    """Read and validate a prediction parquet; returns (boxes, number of dropped extra-frame rows)."""
    path = Path(path)
    table = _read_parquet(path, "predictions")
    _check_columns(table, PRED_COLUMNS, path, "predictions")
    fids = _LazyFrameIds(table)
    box = _box_array(table)
    score = table.column("score").to_numpy(zero_copy_only=False).astype(np.float64)
    label = table.column("label").to_numpy(zero_copy_only=False)
    _finite(box, "box values", path, fids)
    _finite(score, "scores", path, fids)
    check_labels(label, path)
    frame = _frame_codes(table, frame_index)
    extra = frame < 0
    if extra.any() and not allow_extra_frames:
        rows = np.flatnonzero(extra)
        names = {fids[int(r)] for r in rows[:10000]}
        raise DataError(
            f"{int(extra.sum())} prediction(s) in {len(names)}{'+' if len(rows) > 10000 else ''} frame(s) not in the "
            f"ground truth (first: {fids[int(rows[0])]}); pass --allow-extra-frames to drop them",
            path,
        )
    keep = ~extra
    return (
        Boxes(frame=frame[keep], box=box[keep].astype(np.float32), label=label[keep].astype(np.int64),
              score=score[keep].astype(np.float32)),
        int(extra.sum()),
    )


class _LazyFrameIds:
    """Row -> frame id, read from the table only when an error message needs one."""

    def __init__(self, table: pa.Table):
        self.col = table.column("frame_id")

    def __getitem__(self, row: int) -> str:
        return self.col[row].as_py()


def load_ground_truth_table(path: str | Path) -> tuple[pa.Table, list[str]]:
    """Ground-truth parquet -> (table, all frame ids incl. frames without objects)."""
    path = Path(path)
    table = _read_parquet(path, "ground truth")
    _check_columns(table, GT_COLUMNS, path, "ground truth")
    meta = (table.schema.metadata or {}).get(FRAME_IDS_META)
    frames = list(dict.fromkeys(json.loads(meta) if meta else []))
    seen = set(frames)
    frames += [f for f in dict.fromkeys(table.column("frame_id").to_pylist()) if f not in seen]
    return table, frames


def ground_truth_from_table(table: pa.Table, frame_index: dict[str, int], path: str | Path) -> Boxes:
    """Validate a GT table (cache labels or parquet) into :class:`Boxes`, signs dropped."""
    path = Path(path)
    fids = _LazyFrameIds(table)
    box = _box_array(table)
    _finite(box, "box values", path, fids)
    label = table.column("label").to_numpy(zero_copy_only=False).astype(np.int64)
    bad = ~np.isin(label, (*CLASS_TYPES, 3))
    if bad.any():
        raise DataError(f"unknown ground-truth label {label[bad][0].item()!r} in {int(bad.sum())} row(s)", path)
    keep = label != 3  # signs are not evaluated
    ids = table.column("id").to_pylist() if "id" in table.column_names else [f"gt{i}" for i in range(table.num_rows)]
    return Boxes(
        frame=_frame_codes(table, frame_index)[keep],
        box=box[keep].astype(np.float32),
        label=label[keep],
        num_points=table.column("num_points").to_numpy(zero_copy_only=False).astype(np.int64)[keep],
        difficulty=table.column("difficulty").to_numpy(zero_copy_only=False).astype(np.int64)[keep],
        ids=np.asarray(ids, dtype=object)[keep],
    )


def write_ground_truth(table: pa.Table, frame_ids: list[str], path: str | Path) -> None:
    """Write a GT table with the frame list in its metadata (frames without objects included)."""
    meta = dict(table.schema.metadata or {})
    meta[FRAME_IDS_META] = json.dumps(list(frame_ids)).encode()
    write_parquet_atomic(table.replace_schema_metadata(meta), Path(path))


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    """Write a parquet table atomically (temp file + rename), creating the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)


def select(pred: Boxes, cfg: EvalConfig) -> Boxes:
    """Score threshold -> per-class NMS -> top-N per frame."""
    keep = pred.score >= np.float32(cfg.score_threshold)
    sel = pred.take(keep)
    if cfg.nms_classes:
        import torch

        from conquer.ops.nms import rotated_nms

        nms_types = [CLASS_TYPES[CLASS_SHORT.index(c)] for c in cfg.nms_classes]
        in_nms = np.isin(sel.label, nms_types)
        keep = ~in_nms | (sel.score >= np.float32(cfg.nms_score_threshold))
        sel = sel.take(keep)
        in_nms = np.isin(sel.label, nms_types)
        idx = np.flatnonzero(in_nms)
        if len(idx):
            group = sel.frame[idx] * 8 + sel.label[idx]
            kept = rotated_nms(
                torch.from_numpy(sel.box[idx].astype(np.float64)),
                torch.from_numpy(sel.score[idx]),
                torch.from_numpy(group),
                cfg.nms_iou_threshold,
                cfg.nms_mode,
            ).numpy()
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
    dist = np.linalg.norm(box[:, :3].astype(np.float64), axis=1)
    return np.searchsorted(np.asarray(edges), dist, side="right")


def _ap_block(
    pred: Boxes,
    gt: Boxes,
    cfg: EvalConfig,
    collect: dict | None = None,
    subset_of: tuple[dict, np.ndarray, np.ndarray] | None = None,
    frame_group: tuple[np.ndarray, int] | None = None,
) -> dict:
    """{level: {class: {AP, APH} | None, mAP, mAPH}} for one pair of box sets.

    ``subset_of = (collect of the full sets, pred mask, gt mask)`` reuses the full sets'
    IoU pairs for a subset (the range breakdown) instead of recomputing them.
    ``frame_group = (group of each frame, n_groups)`` keeps the counts per group (segment)
    in ``collect["match"]``; the metrics are those of their sum.
    """
    out = {f"LEVEL_{L}": {} for L in LEVELS}
    gt_level = effective_level(gt.difficulty, gt.num_points)
    has_points = gt.num_points > 0
    for ci, (name, code) in enumerate(zip(CLASS_NAMES, CLASS_TYPES)):
        pm = pred.label == code
        gm = has_points & (gt.label == code)
        match: dict | None = {} if collect is not None else None
        pairs = None
        if subset_of is not None:
            full, pmask, gmask = subset_of
            fp_idx, fg_idx, fmatch, _ = full["match"][code]
            pairs = subset_pairs(fmatch["pairs"], pmask[fp_idx], gmask[fg_idx])
        groups = None
        if frame_group is not None:
            fg, n_groups = frame_group
            groups = (fg[pred.frame[pm]], fg[gt.frame[gm]], n_groups)
        grouped = class_counts(
            pred.box[pm], pred.score[pm], pred.frame[pm], gt.box[gm], gt.frame[gm], gt_level[gm],
            cfg.iou_thresholds[ci], match_out=match, pairs=pairs, min_iou_of_interest=cfg.duplicate_iou,
            groups=groups,
        )
        counts = grouped.total()
        for L in LEVELS:
            block = out[f"LEVEL_{L}"]
            if counts.num_gt[L] == 0:
                block[name] = None
                continue
            p, ph, r = precision_recall(counts, L)
            block[name] = {"AP": average_precision(p, r), "APH": average_precision(ph, r), "num_gt": counts.num_gt[L]}
            if collect is not None:
                collect.setdefault("pr", []).append((name, L, p, ph, r))
        if collect is not None:
            collect.setdefault("match", {})[code] = (np.flatnonzero(pm), np.flatnonzero(gm), match, grouped)
    for L in LEVELS:
        block = out[f"LEVEL_{L}"]
        vals = [v for k, v in block.items() if k in CLASS_NAMES and v is not None]
        block["mAP"] = float(np.mean([v["AP"] for v in vals])) if vals else None
        block["mAPH"] = float(np.mean([v["APH"] for v in vals])) if vals else None
    return out


def _use_official_ap(pred: Boxes, gt: Boxes, metrics: dict) -> None:
    """Replace AP / APH (main table and range breakdown) by the official op's numbers."""
    from conquer.eval.official_backend import official_metrics

    keep = gt.num_points > 0
    off = official_metrics({
        "pd_box": pred.box, "pd_type": pred.label, "pd_score": pred.score, "pd_frame": pred.frame,
        "gt_box": gt.box[keep], "gt_type": gt.label[keep], "gt_frame": gt.frame[keep],
        "gt_level": effective_level(gt.difficulty, gt.num_points)[keep],
    })
    wod = {"Vehicle": "VEHICLE", "Pedestrian": "PEDESTRIAN", "Cyclist": "CYCLIST"}

    def patch(block: dict, key) -> None:
        for L in LEVELS:
            lv = block[f"LEVEL_{L}"]
            for name in CLASS_NAMES:
                if lv[name] is not None:
                    lv[name].update(off[key(wod[name], L)])
            vals = [lv[n] for n in CLASS_NAMES if lv[n] is not None]
            if vals:
                lv["mAP"] = float(np.mean([v["AP"] for v in vals]))
                lv["mAPH"] = float(np.mean([v["APH"] for v in vals]))

    patch(metrics, lambda n, L: f"OBJECT_TYPE_TYPE_{n}_LEVEL_{L}")
    for shard, block in metrics["range"].items():
        patch(block, lambda n, L, s=shard: f"RANGE_TYPE_{n}_{s}_LEVEL_{L}")


def _outcomes(pred: Boxes, gt: Boxes, matches: dict, cfg: EvalConfig) -> dict[str, np.ndarray]:
    """Per selected prediction: outcome (TP / FP / duplicate_FP / matched_no_heading), matched GT id, IoU."""
    n = len(pred.frame)
    outcome = np.full(n, "FP", dtype=object)
    matched_gt = np.full(n, None, dtype=object)
    best_iou = np.zeros(n, dtype=np.float32)
    for code, (pidx, gidx, match, _) in matches.items():
        m = match["pd_match"]
        best_iou[pidx] = match["pd_iou"]
        hit = m >= 0
        outcome[pidx[hit]] = "TP"
        matched_gt[pidx[hit]] = gt.ids[gidx[m[hit]]]
        # Duplicate FP: overlaps (IoU >= duplicate_iou) a GT that another prediction matched.
        taken = np.zeros(len(gidx), dtype=bool)
        taken[m[hit]] = True
        best_gt = match["pd_best_gt"]
        dup = (~hit) & (best_gt >= 0) & (match["pd_iou"] >= np.float32(cfg.duplicate_iou))
        dup[dup] = taken[best_gt[dup]]
        outcome[pidx[dup]] = "duplicate_FP"
    return {"outcome": outcome, "matched_gt_id": matched_gt, "iou": best_iou}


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
    fp = (outcome == "FP") | (outcome == "duplicate_FP")
    dup = outcome == "duplicate_FP"
    for name, code in zip(CLASS_NAMES, CLASS_TYPES):
        c = pred.label == code
        out["false_positives"][name] = int((fp & c).sum())
        out["duplicate_false_positives"][name] = int((dup & c).sum())
    out["false_positives_per_scene"] = float(fp.sum() / num_frames) if num_frames else 0.0
    out["duplicate_false_positives_per_scene"] = float(dup.sum() / num_frames) if num_frames else 0.0
    return out


def evaluate_variant(pred_all: Boxes, gt: Boxes, frame_ids: list[str], cfg: EvalConfig,
                     meta: dict) -> tuple[dict, pa.Table, pa.Table, SegmentCounts]:
    """Metrics dict, P/R table, annotated selected predictions and per-segment counts of one selection."""
    pred = select(pred_all, cfg)
    collect: dict = {}
    frame_segment, segments = segment_groups(frame_ids)
    metrics = _ap_block(pred, gt, cfg, collect, frame_group=(frame_segment, len(segments)))
    # Range breakdown: GTs and predictions each by their own distance.
    pr_shard, gt_shard = _range_of(pred.box, cfg.range_edges), _range_of(gt.box, cfg.range_edges)
    edges = (0.0, *cfg.range_edges, math.inf)
    metrics["range"] = {}
    for s in range(len(edges) - 1):
        name = f"[{edges[s]:g}, {edges[s + 1]:g})" if math.isfinite(edges[s + 1]) else f"[{edges[s]:g}, +inf)"
        pm, gm = pr_shard == s, gt_shard == s
        metrics["range"][name] = _ap_block(pred.take(pm), gt.take(gm), cfg, subset_of=(collect, pm, gm))
    if cfg.metrics_backend == "official":
        _use_official_ap(pred, gt, metrics)
    outcomes = _outcomes(pred, gt, collect["match"], cfg)
    metrics["sparsity"] = _sparsity(pred, outcomes["outcome"], len(frame_ids))
    by_segment = build_segment_counts(segments, frame_segment, pred.frame, pred.label, outcomes["outcome"],
                                      {code: m[3] for code, m in collect["match"].items()}, CLASS_TYPES)
    metrics["meta"] = {
        **meta,
        "variant": cfg.variant_name(),
        "selection": {
            "score_threshold": cfg.score_threshold,
            "nms_classes": list(cfg.nms_classes),
            "nms_iou_threshold": cfg.nms_iou_threshold if cfg.nms_classes else None,
            "nms_score_threshold": cfg.nms_score_threshold if cfg.nms_classes else None,
            "nms_mode": cfg.nms_mode if cfg.nms_classes else None,
            "top_n": cfg.top_n or None,
            "order": "score threshold -> NMS -> top-N",
        },
        "iou_thresholds": dict(zip(CLASS_NAMES, cfg.iou_thresholds)),
        "metrics_backend": cfg.metrics_backend,
        "conquer_version": __version__,
    }
    pr_rows = collect.get("pr", [])
    pr = pa.table(
        {
            "class": pa.array([n for n, L, *_ in pr_rows for _ in SCORE_CUTOFFS], pa.string()),
            "level": pa.array([L for n, L, *_ in pr_rows for _ in SCORE_CUTOFFS], pa.int8()),
            "score_cutoff": pa.array(np.tile(SCORE_CUTOFFS, len(pr_rows)), pa.float32()),
            "precision": pa.array(np.concatenate([r[2] for r in pr_rows]) if pr_rows else [], pa.float32()),
            "precision_heading": pa.array(np.concatenate([r[3] for r in pr_rows]) if pr_rows else [], pa.float32()),
            "recall": pa.array(np.concatenate([r[4] for r in pr_rows]) if pr_rows else [], pa.float32()),
        }
    )
    fids = np.asarray(frame_ids, dtype=object)
    selected = pa.table(
        {
            "frame_id": pa.array(fids[pred.frame].tolist(), pa.string()),
            **{c: pa.array(pred.box[:, i]) for i, c in enumerate(BOX_COLUMNS)},
            "score": pa.array(pred.score),
            "label": pa.array(pred.label.astype(np.int8)),
            **{k: pa.array(list(v) if k != "iou" else v) for k, v in outcomes.items()},
        }
    )
    return metrics, pr, selected, by_segment


def prediction_source(path: str | Path) -> PredictionSource | None:
    """What ``conquer predict`` recorded it kept (from the schema only); None without a record."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return None  # load_predictions says what is wrong with it
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowInvalid, OSError):
        return None
    return PredictionSource.from_metadata(schema.metadata, path)


def frames_maybe_short(pred_all: Boxes, selected: pa.Table, frame_index: dict[str, int], cfg: EvalConfig,
                       source: PredictionSource | None) -> int:
    """Frames where a top-N after NMS could differ from the one over all pairs: NMS left fewer
    than N, the threshold admits pairs below the floor, and the file lacks some of the frame's pairs."""
    if source is None or not (cfg.nms_classes and cfg.top_n) or source.covers(cfg)[0]:
        return 0
    n = len(frame_index)
    kept = np.bincount(_frame_codes(selected, frame_index), minlength=n)
    held = np.bincount(pred_all.frame, minlength=n)
    return int(((kept < cfg.top_n) & (held < source.pairs_per_frame)).sum())


def file_digest(path: str | Path) -> str:
    """Short sha256 of a file, for metrics.json meta."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()[:16]


@dataclass
class EvalResult:
    variants: dict[str, dict] = field(default_factory=dict)  # variant name -> metrics
    dropped_extra: int = 0
    notes: list[str] = field(default_factory=list)  # caveats for the user, one line each


def run_eval(
    predictions: str | Path,
    out_dir: str | Path,
    cfg: EvalConfig,
    cache: str | Path | None = None,
    ground_truth: str | Path | None = None,
    allow_extra_frames: bool = False,
    meta: dict | None = None,
) -> EvalResult:
    """Evaluate a prediction file; writes ``out_dir/<variant>/`` for the selection and its no-NMS twin."""
    if (cache is None) == (ground_truth is None):
        raise ConquerError("give exactly one of --cache or --ground-truth")
    variants = [cfg]
    if cfg.nms_classes:
        variants.insert(0, dataclasses.replace(cfg, nms_classes=()))
    # Refuse a selection the file cannot serve before reading anything else.
    source = prediction_source(predictions)
    for v in variants:
        check_servable(v, source, predictions)
    if cache is not None:
        from conquer.data.cache import CacheSplit

        split = CacheSplit(cache)
        frame_ids = list(split.frame_ids)
        gt_table, gt_source = split.labels_table(), str(cache)
    else:
        gt_table, frame_ids = load_ground_truth_table(ground_truth)
        gt_source = str(ground_truth)
    frame_index = {f: i for i, f in enumerate(frame_ids)}
    gt = ground_truth_from_table(gt_table, frame_index, ground_truth or cache)
    pred, dropped = load_predictions(predictions, frame_index, allow_extra_frames)
    base_meta = {
        "predictions": str(predictions),
        "predictions_sha256": file_digest(predictions),
        "ground_truth": gt_source,
        "frames": len(frame_ids),
        "dropped_extra_frame_predictions": dropped,
        "prediction_source": None if source is None else dataclasses.asdict(source),
        **(meta or {}),
    }
    result = EvalResult(dropped_extra=dropped)
    out_dir = Path(out_dir)
    for v in variants:
        metrics, pr, selected, by_segment = evaluate_variant(pred, gt, frame_ids, v, base_meta)
        short = frames_maybe_short(pred, selected, frame_index, v, source)
        metrics["meta"]["selection"]["frames_maybe_short_of_top_n"] = short
        if short:
            result.notes.append(
                f"{v.variant_name()}: in {short} frame(s) NMS left fewer than {v.top_n} predictions, and pairs "
                f"below the file's floor {source.score_floor:g} that the file left out could have filled them")
        folder = out_dir / v.variant_name()
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / ".metrics.json.tmp"
        tmp.write_text(json.dumps(metrics, indent=2) + "\n")
        os.replace(tmp, folder / "metrics.json")
        write_parquet_atomic(pr, folder / "pr.parquet")
        write_parquet_atomic(selected, folder / "predictions.parquet")
        write_parquet_atomic(by_segment.to_table(), folder / SEGMENT_COUNTS_FILE)
        result.variants[v.variant_name()] = metrics
    return result
