"""The two config families' differences: every key on which a released config differs from
its paper twin (docs/fidelity.md explains each row).

Usage: .venv/bin/python benchmarks/config_diff.py
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conquer.config import load_config  # noqa: E402
from conquer.config.changes import flatten  # noqa: E402

PAIRS = (("voxel_detr_wod", "voxel_detr_wod_released"), ("conquer_wod", "conquer_wod_released"))


def flat(name: str) -> dict:
    """A config's resolved values by dotted key."""
    return flatten(load_config(ROOT / "configs" / f"{name}.toml").to_dict())


def main() -> None:
    for paper, released in PAIRS:
        a, b = flat(paper), flat(released)
        diff = {k: (a[k], b[k]) for k in a if a[k] != b[k] and k != "name"}
        print(f"{paper} -> {released}: {len(diff)} keys")
        for k, (x, y) in diff.items():
            print(f"  {k}: {x!r} -> {y!r}")


if __name__ == "__main__":
    main()
