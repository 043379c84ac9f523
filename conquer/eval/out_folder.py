"""Where an eval writes: its own folder, never one that holds an earlier eval's results.

Without ``--out`` an eval gets a folder named by what it evaluated and how: the checkpoint (or
the prediction file's stem) and the selection's variant name (``score0.1+nms-ped-cyc-score0.1``,
``top300``: the options that change the numbers), with ``-2``, ``-3``... after it where that
folder is taken. A folder given by ``--out`` that holds an earlier eval is refused, unless
``--overwrite`` says to replace it.
"""

from __future__ import annotations

import json
from pathlib import Path

from conquer.errors import ConquerError


def earlier_eval(out: Path) -> list[str]:
    """The variant folders of an eval in ``out`` (a ``metrics.json`` that names its own folder
    as its variant), and its ``predictions.parquet`` (a checkpoint's)."""
    if not out.is_dir():
        return []
    found = []
    for metrics in sorted(out.glob("*/metrics.json")):
        try:
            variant = json.loads(metrics.read_text()).get("meta", {}).get("variant")
        except (OSError, ValueError):
            continue
        if variant == metrics.parent.name:
            found.append(metrics.parent.name)
    if (out / "predictions.parquet").is_file():
        found.append("predictions.parquet")
    return found


def free_folder(base: Path, name: str) -> Path:
    """``base/name``, or ``base/name-2``, ``-3``... : the first that holds no eval."""
    k = 1
    while earlier_eval(folder := base / (name if k == 1 else f"{name}-{k}")):
        k += 1
    return folder


def check_out_folder(out: Path, overwrite: bool) -> None:
    """Refuse an ``--out`` folder that holds an earlier eval, unless ``overwrite``."""
    found = earlier_eval(out)
    if found and not overwrite:
        raise ConquerError(f"--out {out} holds an earlier eval ({', '.join(found)}): choose another --out, leave it "
                           "out (each eval then gets its own folder), or pass --overwrite to replace it")
