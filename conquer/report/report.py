"""`conquer report`: eval folders -> ``tables.md``, ``tables.csv`` and PNG plots.

Outputs (all written atomically)::

    tables.md                 the claims and any other models' comparisons (bootstrap intervals), the tables
                              below, the plots and the picture
    tables.csv                the same tables, one CSV block each
    pr_curves.png             per-class precision-recall at LEVEL_2
    predictions_per_scene.png histogram per run and selection
    nms_effects.png           APH/L2 per class with / without NMS
    crowded_frame.png         the most crowded evaluated frame, Voxel-DETR beside ConQueR
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from conquer.eval.bootstrap import DEFAULT_RESAMPLES, DEFAULT_SEED
from conquer.eval.selection import SCORE_01
from conquer.files import write_text_atomic
from conquer.report import plots
from conquer.report.claims import claims_table
from conquer.report.collect import EvalRecord, collect
from conquer.report.comparisons import comparisons_table
from conquer.report.tables import Table, all_tables, to_csv, to_markdown
from conquer.report.training import training_table


@dataclass
class ReportResult:
    out: Path
    records: list[EvalRecord]
    tables: list[Table]
    files: list[Path] = field(default_factory=list)


def _write(path: Path, text: str) -> Path:
    return write_text_atomic(path, text)


def _picture_records(records: list[EvalRecord]) -> list[EvalRecord]:
    """One record per model family for the picture: score >= 0.1 without NMS (the same
    selection for both, so duplicates are compared like for like), the family's default run."""
    chosen: dict[str, EvalRecord] = {}
    for r in records:
        if r.selection_id != SCORE_01 or not (r.path / "predictions.parquet").exists():
            continue
        best = chosen.get(r.model_label)
        if best is None or len(r.diff) < len(best.diff):
            chosen[r.model_label] = r
    return [chosen[k] for k in ("Voxel-DETR", "ConQueR") if k in chosen]


def make_report(inputs: list[Path], out: Path, paper: bool = True, picture: bool = True,
                title: str = "ConQueR / Voxel-DETR report", resamples: int = DEFAULT_RESAMPLES,
                bootstrap_seed: int = DEFAULT_SEED) -> ReportResult:
    """Collect eval records under ``inputs`` and write the report to ``out`` (the claims
    table first when both sides of a claim were evaluated)."""
    records = collect(inputs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tables = all_tables(records, paper)
    claims = claims_table(records, resamples, bootstrap_seed)
    training = training_table(records)
    comparisons = comparisons_table(records, resamples, bootstrap_seed)
    if comparisons is not None:
        tables.insert(0, comparisons)
    if training is not None:
        tables.insert(0, training)
    if claims is not None:
        tables.insert(0, claims)
    files = [plots.pr_curves(records, out / "pr_curves.png"),
             plots.predictions_per_scene(records, out / "predictions_per_scene.png")]
    nms = plots.nms_bars(records, out / "nms_effects.png")
    if nms is not None:
        files.append(nms)
    extra = [f"{len({r.run_key for r in records})} run(s), {len(records)} evaluation(s): "
             + ", ".join(sorted({str(r.path.parent) for r in records})) + "\n"]
    pics = _picture_records(records) if picture else []
    if pics:
        from conquer.data.cache import CacheSplit
        from conquer.data.layout import is_split_dir
        from conquer.report.bev import crowded_frame, show

        cache = Path(pics[0].meta.get("ground_truth", ""))
        if is_split_dir(cache):
            frame = crowded_frame(CacheSplit(cache))
            shown = show(cache, frame, out / "crowded_frame.png",
                         [(f"{r.model_label}: {r.label}, {r.selection_label}", r.path / "predictions.parquet")
                          for r in pics])
            files.append(out / "crowded_frame.png")
            dup = {k: v.get("duplicate_FP", 0) for k, v in shown["counts"].items()}
            extra.append(f"\n## The most crowded evaluated frame\n\n![crowded frame](crowded_frame.png)\n\n"
                         f"Frame `{shown['frame_id']}`; duplicate false positives: "
                         + ", ".join(f"{k.split(':')[0]} {v}" for k, v in dup.items()) + ".\n")
    extra.append("\n## Plots\n\n" + "".join(f"![{f.stem}]({f.name})\n" for f in files if f.name != "crowded_frame.png")
                 + "\n")
    files.append(_write(out / "tables.md", to_markdown(tables, title, "".join(extra))))
    files.append(_write(out / "tables.csv", to_csv(tables)))
    return ReportResult(out, records, tables, files)
