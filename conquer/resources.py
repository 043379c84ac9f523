"""The configs and pipelines that ship with conquer, found by name.

A wheel holds them inside the package (``conquer/configs``, ``conquer/pipelines``: pyproject.toml
maps the repository's top-level ``configs/`` and ``pipelines/`` there); a source checkout (an
editable install) reads those top-level folders themselves. So ``--config voxel_detr_tiny``,
``--config voxel_detr_tiny.toml`` and ``--config configs/voxel_detr_tiny.toml`` (the docs'
spelling, written for a checkout) all work from any folder once the file is not there.
"""

from __future__ import annotations

from pathlib import Path

from conquer.errors import ConquerError

_PACKAGE = Path(__file__).resolve().parent
#: The folders of shipped files, by what they hold.
FOLDERS = {"config": "configs", "pipeline": "pipelines"}


def shipped_dir(folder: str) -> Path | None:
    """Where the shipped ``configs`` / ``pipelines`` are: inside the installed package, else
    the top of a source checkout (recognised by its pyproject.toml); None when neither."""
    packaged = _PACKAGE / folder
    if packaged.is_dir():
        return packaged
    checkout = _PACKAGE.parent
    if (checkout / "pyproject.toml").is_file() and (checkout / folder).is_dir():
        return checkout / folder
    return None


def shipped_files(folder: str) -> dict[str, Path]:
    """Name (the file name less ``.toml``) -> file, sorted by name."""
    where = shipped_dir(folder)
    if where is None:
        return {}
    return {p.stem: p for p in sorted(where.glob("*.toml"))}


def _shipped_name(path: Path, folder: str) -> str | None:
    """The name a path means when it is no file: ``NAME``, ``NAME.toml`` or ``FOLDER/NAME.toml``."""
    if path.is_absolute() or path.parent not in (Path("."), Path(folder)):
        return None
    return path.name[: -len(".toml")] if path.name.endswith(".toml") else path.name


def shipped_file(path: str | Path, kind: str) -> Path | None:
    """The shipped file (``kind``: "config" or "pipeline") that ``path`` names, or None."""
    folder = FOLDERS[kind]
    name = _shipped_name(Path(path), folder)
    return None if name is None else shipped_files(folder).get(name)


def not_found(path: str | Path, kind: str) -> str:
    """The message for a file that is neither there nor shipped: it lists the shipped names."""
    folder = FOLDERS[kind]
    listed = ", ".join(shipped_files(folder)) or "none found"
    return f"{kind} file not found: {path} (shipped {folder}: {listed}; `conquer configs` describes them)"


def resolve_shipped(path: str | Path, kind: str, error: type[ConquerError] = ConquerError) -> Path:
    """``path`` itself when it exists, else the shipped file it names; an ``error`` listing
    the shipped files when neither."""
    path = Path(path)
    if path.exists():
        return path
    found = shipped_file(path, kind)
    if found is None:
        raise error(not_found(path, kind))
    return found


def header_line(path: Path) -> str:
    """The first line of a file's leading comment, without the ``#`` (empty when it has none)."""
    for line in path.read_text().splitlines():
        text = line.strip()
        if not text:
            continue
        return text.lstrip("#").strip() if text.startswith("#") else ""
    return ""
