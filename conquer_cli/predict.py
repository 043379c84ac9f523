"""`conquer predict`: a checkpoint's predictions for a prepared split, in eval's schema."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import typer

from conquer.config.train import PredictConfig
from conquer_cli.console import device_option, help_text, info, progress

if TYPE_CHECKING:
    from conquer.config import Config
    from conquer.eval.selection import Selection

_DEFAULT = PredictConfig()

HELP = help_text(f"""Predict every frame of a prepared split (test splits included: no labels needed).

Writes a parquet of frame_id, x, y, z, length, width, height, heading, score, label (WOD type codes), the input of
conquer eval and conquer export. Per frame it keeps the union of the --top-n best (query, class) pairs and every pair
scoring at least --score-floor (defaults: the checkpoint config's predict section, by default top_n = {_DEFAULT.top_n}
and score_floor = {_DEFAULT.score_floor:g}), and records both in the file's metadata: conquer eval serves its top-N and
its score-threshold selections from the one file and refuses a selection that would need pairs the file left out. The
metadata also names the checkpoint, its step and config hash, which conquer eval copies into its metrics.json.

Examples:

conquer predict --checkpoint runs/tiny/checkpoints/best.pt --cache data/demo/cache/val --out preds.parquet

conquer predict --checkpoint runs/paper/checkpoints/last.pt --cache cache/test --out test.parquet --device cuda
""")


class Predicted(NamedTuple):
    """What :func:`run_predict` wrote: the file, the checkpoint's config and state, and the frame count."""

    path: Path
    config: Config
    state: dict
    frames: int

    def summary(self) -> str:
        """``out.parquet (12,345 rows, 40 frames)``: the row count from the file's footer."""
        import pyarrow.parquet as pq

        rows = pq.read_metadata(self.path).num_rows
        return f"{self.path} ({rows:,} rows, {self.frames:,} frames)"


def threads_option() -> typer.Option:
    """``--threads N``: torch's CPU threads for a prediction."""
    return typer.Option(None, "--threads", min=1, help="torch CPU threads for the prediction (default: torch's, the "
                                                      "cores); a fixed count gives the same predictions on any load.")


def run_predict(checkpoint: Path, cache: Path, out: Path, device: str, batch_size: int | None = None,
                top_n: int | None = None, score_floor: float | None = None, label: str = "predict",
                serve: Selection | None = None, threads: int | None = None) -> Predicted:
    """Predict ``cache`` with ``checkpoint`` into ``out``, with a progress bar; ``threads``: torch's
    CPU threads (a thread count changes float summation order, so fix it for figures that
    reproduce to the digit).

    See :func:`conquer.inference.predict_checkpoint` for the defaults and ``serve``.
    """
    import torch

    from conquer.inference import load_model, predict_checkpoint

    if threads is not None:
        torch.set_num_threads(threads)

    loaded = load_model(checkpoint, device)
    bar = progress("frames")
    # The split's frame count, frames without predictions included (the table only lists the others).
    frames = [0]

    def on_progress(done: int, total: int) -> None:
        frames[0] = total
        bar.update(task, completed=done, total=total)

    with bar:
        task = bar.add_task(label, total=None)
        path = predict_checkpoint(loaded, cache, out, batch_size=batch_size, top_n=top_n, score_floor=score_floor,
                                  serve=serve, on_progress=on_progress)
    return Predicted(path, loaded.config, loaded.state, frames[0])


def predict_command(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="A checkpoint .pt of conquer train."),
    cache: Path = typer.Option(..., "--cache", help="Prepared split, e.g. data/demo/cache/val."),
    out: Path = typer.Option(..., "--out", help="Prediction parquet to write."),
    device: str = device_option(),
    batch_size: int = typer.Option(None, "--batch-size", min=1,
                                   help=f"Frames per forward pass (default: the config's predict.batch_size, "
                                        f"{_DEFAULT.batch_size})."),
    top_n: int = typer.Option(None, "--top-n", min=1,
                              help=f"Keep the N best (query, class) pairs per frame (default: the config's "
                                   f"predict.top_n, {_DEFAULT.top_n}: Voxel-DETR's top-300)."),
    score_floor: float = typer.Option(None, "--score-floor", min=0.0, max=1.0,
                                      help=f"Also keep every pair scoring at least this (default: the config's "
                                           f"predict.score_floor, {_DEFAULT.score_floor:g}: ConQueR's threshold)."),
    threads: int = threads_option(),
) -> None:
    predicted = run_predict(checkpoint, cache, out, device, batch_size, top_n, score_floor, threads=threads)
    info(f"predictions -> {predicted.summary()}")
