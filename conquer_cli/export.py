"""`conquer export`: predictions parquet -> WOD submission file (``metrics_pb2.Objects``)."""

from __future__ import annotations

from pathlib import Path

import typer

from conquer_cli.console import help_text, info

HELP = help_text("""Write predictions in a format of the WOD evaluation server.

--format wod-bin writes a serialized waymo.open_dataset.Objects message (metrics_pb2.Objects), one Object per prediction
row: box (x, y, z, length, width, height, heading), type = label, score, context_name and frame_timestamp_micros from
frame_id. Give the file(s) to the WOD create_submission tool (waymo_open_dataset/metrics/tools/create_submission), which
wraps them into submission_pb2.Submission shards with the method / account metadata for upload (it drops objects scored
below 0.03); its --input_filenames also takes several files, should one grow past protobuf's 2 GB message limit. Scores
must lie in [0, 1]. The input is validated first and the output is written atomically.

Examples:

conquer export --predictions preds.parquet --format wod-bin --out submission/preds.bin
""")


def export_command(
    predictions: Path = typer.Option(..., "--predictions",
                                     help="Prediction parquet (frame_id, x..heading, score, label)."),
    fmt: str = typer.Option("wod-bin", "--format",
                            help="Output format: wod-bin (metrics_pb2.Objects, the create_submission input)."),
    out: Path = typer.Option(..., "--out", help="Output file, e.g. preds.bin."),
) -> None:
    from conquer.eval.export import FORMATS, export_wod_bin  # scipy / pyarrow: load on use only

    if fmt not in FORMATS:
        raise typer.BadParameter(f"must be {' or '.join(FORMATS)}, got {fmt!r}", param_hint="--format")
    n = export_wod_bin(predictions, out)
    info(f"wrote {n} objects  ->  {out}")
