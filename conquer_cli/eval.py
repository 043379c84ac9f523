"""`conquer eval`: WOD-exact AP/APH (L1/L2), with and without per-class NMS, sparsity, false positives."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from conquer.classes import CLASS_NAMES
from conquer.errors import ConquerError
from conquer.eval.memory import use_system_allocator
from conquer.eval.out_folder import check_out_folder, free_folder
from conquer.eval.selection import EvalConfig, Selection
from conquer_cli.console import INPUTS, OUTPUT, device_option, help_text, info
from conquer_cli.predict import threads_option

if TYPE_CHECKING:
    from conquer.eval.evaluate import EvalResult

# Option defaults are Selection's and EvalConfig's; their field names -> the options that set them.
_DEFAULT = Selection()
_METRICS = EvalConfig().metrics_backend
_OPTION = {"metrics_backend": "--metrics", "nms_mode": "--nms-mode", "max_range": "--max-range", "nms_classes": "--nms"}

HELP = help_text("""Score predictions with the WOD detection metric (AP / APH at LEVEL_1 and LEVEL_2 per class), its
range breakdown, predictions per scene and false-positive counts.

Selection order: --score-threshold, then per-class NMS (--nms), then --top-n per frame. With --nms, the same selection
without NMS is written too, so one call gives the with / without comparison. A file of conquer predict holds per frame
the top N pairs and every pair above a score floor (its metadata says which): a --score-threshold below the floor
without a --top-n of at most N, or a --top-n above N with a threshold below the floor, is refused, since it would need
pairs the file left out. With --checkpoint, the prediction keeps enough for the selection asked. Each variant goes to
OUT/<variant>/ (e.g. score0.1/, score0.1+nms-ped-cyc-score0.1/, top300/) with metrics.json, pr.parquet and
predictions.parquet
(selected predictions with outcome TP / FP / duplicate_FP). Without --out each eval gets a folder of its own, named by
what it evaluated and how: runs/NAME/eval/<checkpoint>/<selection>/ for runs/NAME/checkpoints/<checkpoint>.pt,
./eval/<checkpoint or predictions' stem>/<selection>/ otherwise (<selection>: the variant name, with -2, -3... when
that folder holds an earlier eval), so no eval changes another's results. An --out holding an earlier eval is refused;
with --overwrite it is replaced (its variant folders this call does not write are removed, with a note).

Examples:

conquer eval --predictions preds.parquet --cache data/demo/cache/val --nms ped,cyc

conquer eval --predictions preds.parquet --ground-truth gt.parquet --score-threshold 0 --top-n 300 --out eval/

conquer eval --predictions detections.bin --ground-truth gt.bin --nms ped,cyc

conquer eval --predictions shards/ --ground-truth /data/waymo/validation --out eval/openpcdet

conquer eval --checkpoint runs/tiny/checkpoints/best.pt --cache data/demo/cache/val --nms ped,cyc
""")


def default_out_dir(checkpoint: Path | None, predictions: Path | None = None) -> Path:
    """The folder an eval's own folder goes into: ``runs/NAME/eval/X/`` for
    ``runs/NAME/checkpoints/X.pt``, ``./eval/X/`` for another checkpoint, ``./eval/<stem>/`` for
    a prediction file: one per checkpoint or file, so best.pt and last.pt never mix."""
    if checkpoint is None:
        return Path("eval") / predictions.stem if predictions is not None else Path("eval")
    if checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / "eval" / checkpoint.stem
    return Path("eval") / checkpoint.stem


def _selection(score_threshold: float, nms: str, nms_iou: float, nms_score: float, nms_mode: str, top_n: int,
               metrics: str, max_range: float = 0.0) -> EvalConfig:
    """The selection options -> EvalConfig, whose own checks report here as usage errors of the options."""
    from conquer.eval.selection import SelectionError, parse_nms_classes

    settings = {"score_threshold": score_threshold, "nms_iou_threshold": nms_iou, "nms_score_threshold": nms_score,
                "nms_mode": nms_mode, "top_n": top_n, "max_range": max_range}
    try:  # the metric's choice, then the selection's, then the NMS classes: the first bad one is reported
        EvalConfig(metrics_backend=metrics)
        Selection(**settings)
    except SelectionError as exc:
        raise typer.BadParameter(exc.reason, param_hint=_OPTION[exc.field]) from None
    try:
        classes = parse_nms_classes(nms)
    except ConquerError as exc:
        raise typer.BadParameter(str(exc).replace("--nms: ", ""), param_hint="--nms") from None
    return EvalConfig(Selection(nms_classes=classes, **settings), metrics_backend=metrics)


def _check_inputs(predictions: list[Path] | None, checkpoint: Path | None, cache: Path | None,
                  ground_truth: Path | None, allow_partial: bool = False) -> None:
    """Exactly one ground truth and one prediction source; a checkpoint predicts on a cache split,
    which must be whole (every shard prepared) unless ``allow_partial``."""
    if (cache is None) == (ground_truth is None):
        raise typer.BadParameter("give exactly one of --cache or --ground-truth", param_hint="--cache / --ground-truth")
    if (not predictions) == (checkpoint is None):
        raise typer.BadParameter("give exactly one of --predictions or --checkpoint",
                                 param_hint="--predictions / --checkpoint")
    if checkpoint is not None and cache is None:
        raise typer.BadParameter("--checkpoint predicts on a prepared split: give --cache", param_hint="--cache")
    if cache is not None:
        from conquer.data.completeness import require_whole

        require_whole(cache, allow_partial, "--cache")


def _predict_first(checkpoint: Path, cache: Path, out: Path, device: str, cfg: EvalConfig,
                   threads: int | None = None) -> tuple[Path, dict]:
    """Predict with the checkpoint (keeping what ``cfg`` needs): (prediction file, meta for the metrics)."""
    from conquer.checkpoint import eval_meta
    from conquer_cli.predict import run_predict

    # The checkpoint config's predict section, widened where this selection needs more.
    predicted = run_predict(checkpoint, cache, out / "predictions.parquet", device, serve=cfg.selection,
                            threads=threads)
    return predicted.path, eval_meta(checkpoint, predicted.state, predicted.config)


def _label(label: str | None, predictions: Path | None) -> str | None:
    """``--label``, else the prediction file's stem (given ``predictions``): a blank one is a usage error."""
    if label is not None and not label.strip():
        raise typer.BadParameter("give a non-empty name", param_hint="--label")
    if label is not None:
        return label.strip()
    return None if predictions is None else predictions.stem


def _print_result(result: EvalResult, out: Path) -> None:
    """The ground truth's box counts, notes, then per variant its folder, AP / APH per class and
    level, and the sparsity figures."""
    from conquer.eval.input_notes import ground_truth_line

    if result.ground_truth:
        info(ground_truth_line(result.ground_truth))
    if result.dropped_extra:
        info(f"dropped {result.dropped_extra} predictions of frames not in the ground truth")
    for note in result.notes:
        info(f"note: {note}")
    for name, m in result.variants.items():
        info(f"[bold]{name}[/]  ->  {out / name}/metrics.json")
        for level in ("LEVEL_1", "LEVEL_2"):
            block = m[level]
            cells = []
            for c in CLASS_NAMES:
                v = block[c]
                cells.append(f"{c} -" if v is None else f"{c} {v['AP']:.4f}/{v['APH']:.4f}")
            mean = "-" if block["mAP"] is None else f"{block['mAP']:.4f}/{block['mAPH']:.4f}"
            info(f"  {level} AP/APH  " + "  ".join(cells) + f"  mAP/mAPH {mean}")
        sp = m["sparsity"]
        info(
            f"  predictions/scene {sp['predictions_per_scene_mean']:.1f} "
            f"(median {sp['predictions_per_scene_median']:g}), FP/scene {sp['false_positives_per_scene']:.1f}, "
            f"duplicate FP/scene {sp['duplicate_false_positives_per_scene']:.1f}"
        )


_PREDICTIONS = typer.Option(
    None, "--predictions", rich_help_panel=INPUTS,
    help="Predictions: a parquet (frame_id, x..heading, score, label), or WOD Objects .bin files (any WOD "
         "detector's export; give it several times, or a folder of .bin shards).")
_GROUND_TRUTH = typer.Option(
    None, "--ground-truth", rich_help_panel=INPUTS,
    help="Ground truth: a parquet (box columns, label, num_points, difficulty), a WOD Objects .bin (as the official "
         "metric tool takes it), or WOD segments (a v1 folder of .tfrecord files or a v2 root: their laser labels, "
         "no cache needed).")
_MAX_RANGE = typer.Option(_DEFAULT.max_range, "--max-range", min=0.0,
                          help="Keep ground truth and predictions within this BEV distance (m); 0: all "
                               "(the released code's eval: 100.5).")


def eval_command(
    predictions: list[Path] = _PREDICTIONS,
    checkpoint: Path = typer.Option(None, "--checkpoint", rich_help_panel=INPUTS,
                                    help="Predict with this checkpoint first (needs --cache)."),
    device: str = device_option("With --checkpoint: auto, cpu or cuda."),
    threads: int = threads_option(),
    cache: Path = typer.Option(None, "--cache", rich_help_panel=INPUTS,
                               help="Ground truth from a prepared split, e.g. cache/val."),
    ground_truth: Path = _GROUND_TRUTH,
    out: Path = typer.Option(None, "--out", rich_help_panel=OUTPUT,
                             help="Output folder for the variant folders (default, one per eval: "
                                                 "runs/NAME/eval/<checkpoint>/<selection>/ for runs/NAME/"
                                                 "checkpoints/<checkpoint>.pt, ./eval/<checkpoint or predictions' "
                                                 "stem>/<selection>/ otherwise; -2, -3... when taken)."),
    score_threshold: float = typer.Option(_DEFAULT.score_threshold, "--score-threshold", min=0.0, max=1.0,
                                          help=f"Keep predictions with score >= this "
                                               f"(paper: {_DEFAULT.score_threshold:g})."),
    nms: str = typer.Option(",".join(_DEFAULT.nms_classes) or "none", "--nms",
                            help="Classes to NMS: comma list of veh, ped, cyc, or all / none (paper's best: ped,cyc)."),
    nms_iou: float = typer.Option(_DEFAULT.nms_iou_threshold, "--nms-iou", min=0.0, max=1.0,
                                  help=f"NMS IoU threshold (paper appendix: {_DEFAULT.nms_iou_threshold:g})."),
    nms_score: float = typer.Option(_DEFAULT.nms_score_threshold, "--nms-score", min=0.0, max=1.0,
                                    help=f"Score threshold before NMS "
                                         f"(paper appendix: {_DEFAULT.nms_score_threshold:g})."),
    nms_mode: str = typer.Option(_DEFAULT.nms_mode, "--nms-mode",
                                 help="NMS overlap: bev (default, as OpenPCDet / CenterPoint) or 3d."),
    top_n: int = typer.Option(_DEFAULT.top_n, "--top-n", min=0,
                              help="Keep the N best predictions per frame (0: off; Voxel-DETR's top-300)."),
    max_range: float = _MAX_RANGE,
    allow_extra_frames: bool = typer.Option(
        False, "--allow-extra-frames", help="Drop predictions of frames not in the ground truth instead of failing."),
    metrics: str = typer.Option(
        _METRICS, "--metrics",
        help="AP/APH backend: ours, or official (the WOD op in .venv-wod, leaderboard-identical)."),
    label: str = typer.Option(None, "--label", help="The model's name in conquer report for predictions without a "
                                                    "checkpoint's config (default: the prediction file's name)."),
    allow_partial: bool = typer.Option(False, "--allow-partial",
                                       help="Evaluate on a split some of whose shards are not prepared."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the earlier eval an --out folder holds."),
) -> None:
    from conquer.eval.evaluate import run_eval  # the matching's modules: load on use only

    _check_inputs(predictions, checkpoint, cache, ground_truth, allow_partial)
    cfg = _selection(score_threshold, nms, nms_iou, nms_score, nms_mode, top_n, metrics, max_range)
    first = predictions[0] if predictions else None
    # Without --out, a folder of its own, named by what is evaluated and how.
    out = free_folder(default_out_dir(checkpoint, first), cfg.selection.variant_name()) if out is None else out
    check_out_folder(out, overwrite)
    label = _label(label, first)  # before a checkpoint's prediction: a bad one fails fast
    meta = {}
    if checkpoint is not None:
        predicted, meta = _predict_first(checkpoint, cache, out, device, cfg, threads)
        predictions = [predicted]
    if label:
        meta["label"] = label
    use_system_allocator()  # fewer fresh pages than Arrow's own pool: ~0.1-0.3 s of a WOD-val eval
    result = run_eval(predictions, out, cfg, cache=cache, ground_truth=ground_truth,
                      allow_extra_frames=allow_extra_frames, meta=meta)
    _print_result(result, out)
