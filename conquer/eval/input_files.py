"""What kind of file eval is given: a parquet box table, a WOD ``Objects`` file, or WOD segments.

Told apart by content where the name does not say: a parquet file is named ``.parquet`` or starts
with ``PAR1``; a folder is WOD segments
(v1 ``.tfrecord`` files or a v2 root) for the ground truth, or ``.bin`` shards for predictions; a
``.tfrecord`` file is a v1 segment; any other file is read as an ``Objects`` file (whose reader
says plainly when it is not one).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

from conquer.errors import ConquerError

Kind = Literal["parquet", "objects", "segments"]
_PARQUET_MAGIC = b"PAR1"


def _exists(path: Path, what: str) -> None:
    if not path.exists():
        raise ConquerError(f"{what} not found: {path}")


def is_parquet(path: Path) -> bool:
    """Whether a file is named ``.parquet`` or starts with the parquet magic."""
    if path.suffix == ".parquet":
        return True
    try:
        with path.open("rb") as fh:
            return fh.read(4) == _PARQUET_MAGIC
    except OSError:
        return False


def ground_truth_kind(path: Path) -> Kind:
    """A ground-truth path's kind: parquet table, Objects file, or WOD segments (folder or .tfrecord)."""
    _exists(path, "ground truth")
    if path.is_dir() or path.suffix == ".tfrecord":
        return "segments"
    return "parquet" if is_parquet(path) else "objects"


def prediction_files(given: Sequence[Path]) -> tuple[Kind, list[Path]]:
    """The prediction files of ``--predictions`` (each a file or a folder of ``.bin`` shards) and their
    kind: one parquet table, or any number of Objects files (shards of one set of predictions)."""
    files: list[Path] = []
    for path in given:
        _exists(path, "predictions")
        if path.is_dir():
            shards = sorted(p for p in path.glob("*.bin") if p.is_file())
            if not shards:
                raise ConquerError(f"no .bin files in the predictions folder {path}")
            files.extend(shards)
        else:
            files.append(path)
    parquet = [p for p in files if is_parquet(p)]
    if parquet and len(files) > 1:
        raise ConquerError(f"give one parquet prediction file, or WOD Objects (.bin) files only: got "
                           f"{len(files)} files, {len(parquet)} of them parquet (first: {parquet[0]})")
    return ("parquet" if parquet else "objects"), files
