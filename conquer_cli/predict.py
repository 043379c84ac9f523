"""`conquer predict`: a checkpoint's predictions for a prepared split, in eval's schema."""

from __future__ import annotations

from pathlib import Path

import typer

from conquer.config import Config
from conquer_cli.console import info, progress

HELP = """Predict every frame of a prepared split (test splits included: no labels needed).

Writes a parquet of frame_id, x, y, z, length, width, height, heading, score, label (WOD type codes), the input of conquer eval and conquer export.

Examples:

conquer predict --checkpoint runs/tiny/checkpoints/best.pt --cache data/demo/cache/val --out preds.parquet

conquer predict --checkpoint runs/paper/checkpoints/last.pt --cache cache/test --out test.parquet --device cuda
"""


def load_model(checkpoint: Path, device: str):
    """(model, config, checkpoint state) from a checkpoint, on ``device``."""
    from conquer.config import config_from_dict
    from conquer.models.voxel_detr import VoxelDETR
    from conquer.train.checkpoint import load_checkpoint
    from conquer.train.trainer import resolve_device

    dev = resolve_device(device)
    state = load_checkpoint(checkpoint, map_location=dev)
    cfg = config_from_dict(state["config"])
    model = VoxelDETR(cfg).to(dev)
    model.load_state_dict(state["model"])
    model.eval()
    return model, cfg, state, dev


def run_predict(checkpoint: Path, cache: Path, out: Path, device: str, batch_size: int, max_per_frame: int,
                label: str = "predict") -> tuple[Path, Config, dict]:
    """Predict ``cache`` with ``checkpoint`` into ``out``: (path, config, checkpoint state)."""
    from conquer.inference import predict_split

    model, cfg, state, dev = load_model(checkpoint, device)
    bar = progress("frames")
    with bar:
        task = bar.add_task(label, total=None)
        # predict_split opens the split first (refusing another voxel config before any work).
        path = predict_split(model, cfg, cache, out, dev, batch_size=batch_size, max_per_frame=max_per_frame,
                             on_progress=lambda d, t: bar.update(task, completed=d, total=t))
    return path, cfg, state


def predict_command(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="A checkpoint .pt of conquer train."),
    cache: Path = typer.Option(..., "--cache", help="Prepared split, e.g. data/demo/cache/val."),
    out: Path = typer.Option(..., "--out", help="Prediction parquet to write."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    batch_size: int = typer.Option(4, "--batch-size", min=1),
    max_per_frame: int = typer.Option(300, "--max-per-frame", min=1, help="Best (query, class) pairs kept per frame (Voxel-DETR: 300)."),
) -> None:
    path, _, _ = run_predict(checkpoint, cache, out, device, batch_size, max_per_frame)
    info(f"predictions -> {path}")
