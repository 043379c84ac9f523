"""`conquer prepare` and `conquer info`: build and inspect parquet voxel caches.

The library's prepare and cache modules (pyarrow compute, the WOD protos) load when one of
these commands runs, not with the app: every other command starts without them."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from conquer.data.layout import SPLIT_ALIASES, SPLITS, is_legacy_split_dir, is_split_dir
from conquer.errors import ConquerError
from conquer_cli.console import INPUTS, OUTPUT, console, help_text, info, progress

HELP = help_text("""Convert WOD segments into a parquet voxel cache (one file per segment): v1 .tfrecord files, or a v2
root (the parquet component folders lidar/, lidar_pose/, lidar_calibration/, vehicle_pose/, lidar_box/), read with
pyarrow alone; both give the same cache.

Writes OUT/SPLIT/<segment>.parquet (points, voxels at the config's voxel size, labels), OUT/SPLIT/_manifest.json
and, for train, OUT/train/_gt_database/ (object points for GT-Aug): the split folder reads as a parquet dataset of
its frames (pyarrow.parquet.read_table(OUT/SPLIT)). Parallel over segments; a re-run skips finished segments, so
an interrupted run resumes. A cache built with another voxel config is refused (--overwrite rebuilds).

Examples:

conquer prepare data/demo/raw/train data/demo/cache --split train --config configs/voxel_detr_tiny.toml --workers 2

conquer prepare /wod/validation cache --split validation --config configs/voxel_detr_wod.toml --workers 16 --shard 0/4

conquer prepare /wod_v2/training cache --split training --config configs/voxel_detr_wod.toml --format v2
""")

INFO_HELP = help_text("""Describe a prepared cache split: frames, shards, voxel config, GT database.

Example:  conquer info data/demo/cache/train
""")


def _check_split(value: str) -> str:
    """--split as the cache's name: WOD's folder names map to train / val / test."""
    split = SPLIT_ALIASES.get(value, value)
    if split not in SPLITS:
        raise typer.BadParameter(f"must be one of {', '.join(SPLITS)} (or WOD's {', '.join(SPLIT_ALIASES)}), "
                                 f"got {value!r}")
    return split


def _check_format(value: str) -> str:
    if value not in ("auto", "v1", "v2"):
        raise typer.BadParameter(f"must be auto, v1 or v2, got {value!r}")
    return value


def _parse_shard(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        i, n = (int(x) for x in value.split("/"))
    except ValueError:
        raise typer.BadParameter(f"expected i/n (e.g. 0/4), got {value!r}", param_hint="--shard") from None
    if not 0 <= i < n:
        raise typer.BadParameter(f"needs 0 <= i < n, got {value!r}", param_hint="--shard")
    return i, n


# The command's options (declared here so that its signature reads as one line each).
_SRC = typer.Argument(..., rich_help_panel=INPUTS,
                      help="A .tfrecord file, a folder of them (searched recursively), or a WOD v2 "
                                "root (the folder holding lidar/, lidar_pose/, ...).")
_OUT = typer.Argument(..., rich_help_panel=OUTPUT, help="Cache root; the split goes to OUT/SPLIT/.")
_SPLIT = typer.Option(..., "--split", callback=_check_split, rich_help_panel=OUTPUT,
                      help=f"One of: {', '.join(SPLITS)} (test has no labels), or WOD's "
                           f"{', '.join(SPLIT_ALIASES)}.")
_CONFIG = typer.Option(..., "--config", rich_help_panel=INPUTS,
                       help="Config TOML (its voxel section decides the cache).")
_WORKERS = typer.Option(os.cpu_count() or 1, "--workers", min=1, help="Parallel processes (one segment each).")
_FRAME_STRIDE = typer.Option(1, "--frame-stride", min=1, help="Keep every K-th frame.")
_SHARD = typer.Option(None, "--shard", help="Only segment shard i of n (i/n), to split work across machines.")
_SKIP_CORRUPT = typer.Option(False, "--skip-corrupt", help="Skip damaged segments instead of stopping.")
_OVERWRITE = typer.Option(False, "--overwrite", help="Delete an existing cache of this split first.")
_FORMAT = typer.Option("auto", "--format", callback=_check_format,
                             help="Input format: v1 (.tfrecord), v2 (parquet components) or auto (by what "
                                  "SRC holds).")


def prepare_command(
    src: Path = _SRC,
    out: Path = _OUT,
    split: str = _SPLIT,
    config: Path = _CONFIG,
    workers: int = _WORKERS,
    frame_stride: int = _FRAME_STRIDE,
    shard: str = _SHARD,
    skip_corrupt: bool = _SKIP_CORRUPT,
    overwrite: bool = _OVERWRITE,
    format_: str = _FORMAT,
) -> None:
    from conquer.config import load_config
    from conquer.data.prepare import prepare

    shard_t = _parse_shard(shard)
    cfg = load_config(config)
    # The bar starts on the first progress report, i.e. after prepare() has validated
    # inputs, config and any existing cache, so a refusal prints no empty bar.
    bar = progress("frames")
    task = None

    def on_progress(done: int, total: int) -> None:
        nonlocal task
        if task is None:
            if total == 0:
                return
            bar.start()
            task = bar.add_task(f"prepare {split}", total=total)
        bar.update(task, completed=done, total=total)

    try:
        summary = prepare(src, out, split, cfg, workers=workers, frame_stride=frame_stride, shard=shard_t,
                          skip_corrupt=skip_corrupt, overwrite=overwrite, source_format=format_,
                          on_progress=on_progress)
    finally:
        bar.stop()
    _print_summary(summary, split)


def _print_summary(summary, split: str) -> None:
    """What prepare did: segments and frames, and each segment skipped as corrupt."""
    if not summary.prepared and summary.resumed:
        info(f"{split}: nothing to do, all {len(summary.resumed)} segments already prepared in {summary.out_dir}")
    else:
        rate = summary.frames / summary.seconds if summary.seconds else 0.0
        info(
            f"{split}: prepared {len(summary.prepared)} segments, {summary.frames} frames in {summary.seconds:.1f} s "
            f"({rate:.1f} frames/s) -> {summary.out_dir}"
            + (f"; {len(summary.resumed)} already done" if summary.resumed else "")
            + (f"; GT database: {summary.gt_objects} objects" if split == "train" else "")
        )
    if summary.skipped:
        lost = sum(summary.skipped_frames.values())
        console.print(f"[yellow]skipped {len(summary.skipped)} corrupt segment(s) whole: the {lost} intact frame(s) "
                      f"in them are not in the cache ({summary.frames} frames are), listed in the manifest "
                      f"(`conquer info {summary.out_dir}`):[/]")
        for where, reason in summary.skipped:
            console.print(f"  {reason} ({summary.skipped_frames.get(where, 0)} intact frames)", soft_wrap=True,
                          highlight=False)


def _refuse_cache_root(path: Path) -> None:
    """A cache root (OUT of prepare) given for a split: name the split folders it holds."""
    if not path.is_dir() or is_split_dir(path) or is_legacy_split_dir(path):
        return
    splits = sorted(p for p in path.iterdir() if is_split_dir(p) or is_legacy_split_dir(p))
    if splits:
        raise ConquerError(f"{path} is a cache root: give a split folder: {', '.join(str(p) for p in splits)}")


_VERIFY = typer.Option(False, "--verify", help="Also check every file's sha256 against the manifest (reads "
                                               "the whole split; exit 1 when a file is damaged).")


def info_command(split_dir: Path = typer.Argument(..., help="A prepared split folder, e.g. cache/train."),
                 verify: bool = _VERIFY) -> None:
    from conquer.data.cache import CacheSplit
    from conquer.data.completeness import completeness
    from conquer.data.gt_database import GTDatabaseError, gt_database_summary

    _refuse_cache_root(split_dir)
    cache = CacheSplit(split_dir)
    v = cache.voxel_config
    console.print(f"split        {cache.split}  ({len(cache.shards)} segments, {len(cache)} frames)")
    console.print(f"voxel config {cache.manifest['voxel_fingerprint']}: range {list(v.point_cloud_range)}")
    console.print(f"             voxel {list(v.voxel_size)} (grid {v.grid_size}), "
                  f"max {v.max_points_per_voxel} pts/voxel")
    console.print(f"             returns {list(v.returns)}, intensity {v.intensity_transform}")
    console.print(f"frame stride {cache.frame_stride}")
    whole = completeness(split_dir)
    console.print(f"shards       {whole.describe()}", highlight=False)
    for where, why in whole.skipped:
        frames = whole.skipped_frames.get(where)
        console.print(f"skipped      {why}" + ("" if frames is None else f" ({frames} intact frames, not cached)"),
                      highlight=False, soft_wrap=True)
    damaged = None
    if cache.split == "train":
        try:
            counts = gt_database_summary(split_dir)
            console.print("gt database  " + ", ".join(f"{k} {n}" for k, n in counts.items()))
        except GTDatabaseError as exc:  # said, then the verification (if asked) names every damaged file
            damaged = exc
            console.print(f"gt database  {exc}", highlight=False, soft_wrap=True)
    if verify:
        _verify(split_dir)
    if damaged is not None:
        raise damaged


def _verify(split_dir: Path) -> None:
    """``--verify``: every file against its manifest sha256; a damaged one fails the command."""
    from conquer.data.integrity import verify_split

    result = verify_split(split_dir)
    for path, why in result.damaged:
        console.print(f"damaged      {path}: {why}", highlight=False, soft_wrap=True)
    console.print(f"verified     {result.describe()}", highlight=False)
    if result.damaged:
        raise ConquerError(f"{split_dir}: {result.describe()}: {', '.join(p.name for p, _ in result.damaged)}")
