"""`conquer synth`: write synthetic WOD-format segments."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from conquer.errors import ConquerError
from conquer.synth import PRESETS, get_preset, synthesize
from conquer_cli.console import help_text, info, progress

HELP = help_text(f"""Write valid WOD v1 segments (.tfrecord of Frame protos) of synthetic scenes.

Scenes hold Vehicles, Pedestrians (in groups), Cyclists, poles, signs and walls; range images are ray-cast for all five
lidars. Presets: {", ".join(f"{n} ({p.description})" for n, p in PRESETS.items())}. Existing complete segments are kept,
so an interrupted run resumes.

Example:  conquer synth data/demo/raw/train --segments 8 --frames 20 --preset demo --seed 1
""")


def _check_preset(value: str) -> str:
    if value not in PRESETS:
        raise typer.BadParameter(f"must be one of {', '.join(PRESETS)}, got {value!r}")
    return value


def synth(
    out_dir: Path = typer.Argument(..., help="Folder to write segment-*.tfrecord files into."),
    segments: int = typer.Option(..., "--segments", min=1, help="Number of segments."),
    frames: int = typer.Option(..., "--frames", min=1, help="Frames per segment (10 Hz)."),
    preset: str = typer.Option("demo", "--preset", callback=_check_preset,
                               help=f"Scene preset: {', '.join(PRESETS)}."),
    seed: int = typer.Option(0, "--seed", help="Random seed; segment i uses a seed derived from (seed, i)."),
    workers: int = typer.Option(min(4, os.cpu_count() or 1), "--workers", min=1, help="Parallel processes."),
) -> None:
    spec = get_preset(preset)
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

        paths = synthesize(out_dir, segments, frames, spec, seed=seed, workers=workers, on_segment=done)
    note = f" ({kept} already there)" if kept else ""
    info(f"wrote {len(paths)} segments x {frames} frames ({preset}) to {out_dir}{note}")
