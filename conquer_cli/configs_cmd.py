"""`conquer configs`: the configs and pipelines that ship with conquer, by name."""

from __future__ import annotations

from pathlib import Path

from conquer.errors import ConquerError
from conquer.resources import header_line, shipped_dir, shipped_files
from conquer_cli.console import console, help_text

SHORT_HELP = "List the shipped configs and pipelines (usable by name: --config voxel_detr_tiny)."
HELP = help_text("""List the shipped configs and pipelines.

Each name works wherever a file is asked for, from any folder: --config voxel_detr_tiny (or voxel_detr_tiny.toml, or
configs/voxel_detr_tiny.toml) and conquer run demo. A file of that name in the working folder wins. Per config: the
model (ConQueR is Voxel-DETR with Query Contrast on), and the first line of the file's comment.

Examples:

conquer configs
""")


def _rows(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    """Left-aligned columns, the last one unpadded (it is free text)."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header) - 1)]
    return ["  ".join([*(c.ljust(w) for c, w in zip(r, widths)), r[-1]]).rstrip() for r in [header, *rows]]


def _config_row(name: str, path: Path) -> tuple[str, ...]:
    from conquer.config import load_config

    cfg = load_config(path)
    m = cfg.model
    return (name, m.method, "on" if m.query_contrast.enabled else "off", header_line(path))


def _print(title: str, folder: str, lines: list[str]) -> None:
    console.print(f"{title} ({shipped_dir(folder)}):", markup=False)
    for line in lines:
        console.print(f"  {line}", markup=False)


def configs_command() -> None:
    configs = shipped_files("configs")
    pipelines = shipped_files("pipelines")
    if not configs and not pipelines:
        raise ConquerError("no shipped configs or pipelines found: reinstall conquer")
    if configs:
        rows = [_config_row(name, path) for name, path in configs.items()]
        _print("configs", "configs", _rows(("name", "model", "query contrast", "about"), rows))
    if pipelines:
        if configs:
            console.print()
        rows = [(name, header_line(path)) for name, path in pipelines.items()]
        _print("pipelines (conquer run NAME)", "pipelines", _rows(("name", "about"), rows))
