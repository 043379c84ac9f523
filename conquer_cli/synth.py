"""`conquer synth`: write synthetic WOD-format segments (the renderer loads when the command runs)."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import typer

from conquer.errors import ConquerError
from conquer.synth.presets import CALIBRATIONS, PRESETS, SEGMENT_FORMATS, get_preset
from conquer_cli.console import OUTPUT, help_text, info, progress

HELP = help_text(f"""Write valid WOD segments of synthetic scenes: v1 (.tfrecord of Frame protos, the default) or v2
(--format v2: the parquet component folders lidar/, lidar_pose/, lidar_calibration/, vehicle_pose/, lidar_box/,
stats/ under OUT_DIR, the same Frames).

Scenes hold Vehicles, Pedestrians (in groups), Cyclists, poles, signs and walls; range images are ray-cast for all five
lidars. Presets: {", ".join(f"{n} ({p.description})" for n, p in PRESETS.items())}. Existing complete segments are kept,
so an interrupted run resumes. --world-origin and --calibrations override the preset's (e.g. --world-origin far
--calibrations real: poses ~5e4 m from the world origin and tilted, irregular calibrations, as real WOD frames have).

Examples:

conquer synth data/demo/raw/train --segments 8 --frames 20 --preset demo --seed 1

conquer synth data/demo_v2/training --segments 2 --frames 5 --preset tiny --format v2
""")


def _check_format(value: str) -> str:
    if value not in SEGMENT_FORMATS:
        raise typer.BadParameter(f"must be {' or '.join(SEGMENT_FORMATS)}, got {value!r}")
    return value


def _check_preset(value: str) -> str:
    if value not in PRESETS:
        raise typer.BadParameter(f"must be one of {', '.join(PRESETS)}, got {value!r}")
    return value


def _origin(value: str) -> tuple[float, float, float]:
    """``--world-origin``'s value (``X,Y,Z`` or ``far``) as a point; a usage error otherwise."""
    if value == "far":
        return PRESETS["wod"].world_origin
    try:
        xyz = tuple(float(v) for v in value.split(","))
    except ValueError:
        xyz = ()
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise typer.BadParameter(f"must be X,Y,Z (three numbers, metres) or far, got {value!r}")
    return xyz


def _check_world_origin(value: str | None) -> str | None:
    if value is not None:
        _origin(value)
    return value


def _check_calibrations(value: str | None) -> str | None:
    if value is not None and value not in CALIBRATIONS:
        raise typer.BadParameter(f"must be {' or '.join(CALIBRATIONS)}, got {value!r}")
    return value


def _overrides(world_origin: str | None, calibrations: str | None) -> dict:
    """The preset fields the options override (values already checked)."""
    out: dict = {}
    if world_origin is not None:
        out["world_origin"] = _origin(world_origin)
    if calibrations is not None:
        out["calibrations"] = calibrations
    return out


def synth(
    out_dir: Path = typer.Argument(..., rich_help_panel=OUTPUT,
                                   help="Folder to write segment-*.tfrecord files (v2: component folders) into."),
    segments: int = typer.Option(..., "--segments", min=1, help="Number of segments."),
    frames: int = typer.Option(..., "--frames", min=1, help="Frames per segment (10 Hz)."),
    preset: str = typer.Option("demo", "--preset", callback=_check_preset,
                               help=f"Scene preset: {', '.join(PRESETS)}."),
    seed: int = typer.Option(0, "--seed", help="Random seed; segment i uses a seed derived from (seed, i)."),
    workers: int = typer.Option(min(4, os.cpu_count() or 1), "--workers", min=1, help="Parallel processes."),
    world_origin: str = typer.Option(None, "--world-origin", callback=_check_world_origin,
                                     help="Where the scenes lie in the world frame: X,Y,Z (m), or far (the wod "
                                          f"preset's {', '.join(map(str, PRESETS['wod'].world_origin))}). "
                                          "Default: the preset's."),
    calibrations: str = typer.Option(None, "--calibrations", callback=_check_calibrations,
                                     help=f"Lidar calibrations: {' or '.join(CALIBRATIONS)}. Default: the preset's."),
    format_: str = typer.Option("v1", "--format", callback=_check_format,
                                       help="v1 (.tfrecord files) or v2 (parquet component folders)."),
) -> None:
    from conquer.synth.segment import synthesize

    overrides = _overrides(world_origin, calibrations)
    spec = dataclasses.replace(get_preset(preset), **overrides)
    label = ", ".join([preset, *(f"{key.replace('_', ' ')} {value}" for key, value in overrides.items())])
    if out_dir.exists() and not out_dir.is_dir():
        raise ConquerError(f"output path exists and is not a folder: {out_dir}")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConquerError(f"cannot create output folder {out_dir}: {exc.strerror or exc}") from None
    kept = 0
    with progress("segments") as bar:
        task = bar.add_task(f"synth {preset}", total=segments)

        def done(path: str, written: bool) -> None:
            nonlocal kept
            kept += not written
            bar.advance(task)

        paths = synthesize(out_dir, segments, frames, spec, seed=seed, workers=workers, on_segment=done,
                           fmt=format_)
    note = f" ({kept} already there)" if kept else ""
    info(f"wrote {len(paths)} segments x {frames} frames ({label}, WOD {format_}) to {out_dir}{note}")
