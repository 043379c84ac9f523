"""`conquer report` and `conquer show`: the paper's tables, plots and the BEV picture."""

from __future__ import annotations

from pathlib import Path

import typer

from conquer.eval.bootstrap import DEFAULT_RESAMPLES, DEFAULT_SEED
from conquer_cli.console import INPUTS, OUTPUT, help_text, info

HELP = help_text("""Tables and plots from eval results, in the paper's shape.

INPUTS are variant folders (with metrics.json), eval folders, or any folder above them (a pipeline's output). Writes
OUT/tables.md, OUT/tables.csv and PNG plots: per-class PR curves at LEVEL_2, predictions-per-scene histograms, NMS
effects, and the most crowded evaluated frame with Voxel-DETR beside ConQueR. Tables: the paper's claims measured
(ConQueR vs Voxel-DETR mAPH/L2, duplicate FP/scene, predictions/scene, NMS on ped,cyc; each a 95 % interval from a
paired bootstrap over segments and a verdict), main comparison (AP/APH L1/L2), NMS effects, sparsity, and each ablation
whose variants were evaluated (rows named by their config difference). Runs that differ only in train.seed are one row:
mean±std over the seeds.

Examples:

conquer report runs/ --out reports/demo

conquer report runs/tiny/eval runs/conquer/eval --out reports/cmp --no-paper
""")

SHOW_HELP = help_text("""Draw one frame in bird's-eye view: points by height, GT boxes (dashed), predictions coloured by
eval's outcome (TP green, FP red, duplicate FP orange) with heading ticks. Several --predictions draw side by side.

Examples:

conquer show --cache data/demo/cache/val --frame crowded --out frame.png

conquer show --cache data/demo/cache/val --frame 3
--predictions runs/tiny/eval/best/score0.1/score0.1/predictions.parquet --out frame.png
""")


def report_command(
    inputs: list[Path] = typer.Argument(..., rich_help_panel=INPUTS,
                                        help="Eval variant folders, eval folders or folders above them."),
    out: Path = typer.Option(..., "--out", rich_help_panel=OUTPUT,
                             help="Report folder (tables.md, tables.csv, *.png)."),
    paper: bool = typer.Option(True, "--paper/--no-paper",
                               help="Add the paper's published numbers (WOD val) beside ours."),
    picture: bool = typer.Option(True, "--picture/--no-picture", help="Draw the most crowded evaluated frame."),
    title: str = typer.Option("ConQueR / Voxel-DETR report", "--title", help="Heading of tables.md."),
    resamples: int = typer.Option(DEFAULT_RESAMPLES, "--resamples", min=10,
                                  help="Bootstrap resamples of the claims table."),
    bootstrap_seed: int = typer.Option(DEFAULT_SEED, "--bootstrap-seed", help="Seed of the bootstrap resamples."),
) -> None:
    from conquer.report.report import make_report

    result = make_report(inputs, out, paper=paper, picture=picture, title=title, resamples=resamples,
                         bootstrap_seed=bootstrap_seed)
    info(f"{len(result.records)} evaluation(s), {len(result.tables)} table(s) -> {out}/tables.md")
    for f in result.files:
        info(f"  {f}")


def show_command(
    cache: Path = typer.Option(..., "--cache", help="Prepared split holding the frame."),
    frame: str = typer.Option("crowded", "--frame", help="Frame id, index in the split, or 'crowded' (most GTs)."),
    predictions: list[Path] = typer.Option(
        [], "--predictions", help="Prediction parquet(s) (eval's variant files carry outcomes)."),
    out: Path = typer.Option(Path("frame.png"), "--out", help="PNG to write."),
) -> None:
    from conquer.errors import ConquerError
    from conquer.report.bev import show

    for p in predictions:
        if not p.is_file():
            raise ConquerError(f"--predictions: {p} not found")
    panels = [(str(p.parent.name if p.name == "predictions.parquet" else p.stem), p) for p in predictions] or None
    result = show(cache, frame, out, panels)
    info(f"{result['frame_id']} -> {out}")
