"""The names of a prepared split folder's files, in one place.

The shards are the only files whose name starts with neither ``_`` nor ``.``, so a split
folder is a plain parquet dataset: ``pyarrow.parquet.read_table(split_dir)`` and
``pandas.read_parquet(split_dir)`` read the frames (Arrow skips ``_``- and ``.``-prefixed
files and folders, where the manifests and the GT database live).
"""

from __future__ import annotations

from pathlib import Path

from conquer.errors import ConquerError

#: The cache's split folders.
SPLITS = ("train", "val", "test")
#: WOD's folder names of the splits, accepted for the cache's own (which stay train / val / test).
SPLIT_ALIASES = {"training": "train", "validation": "val", "testing": "test"}


def split_name(name: str) -> str:
    """The cache split of ``name``: train / val / test, or WOD's training / validation / testing."""
    split = SPLIT_ALIASES.get(name, name)
    if split not in SPLITS:
        raise ConquerError(f"--split must be one of {', '.join(SPLITS)} (or WOD's {', '.join(SPLIT_ALIASES)}), "
                           f"got {name!r}")
    return split

#: The cache schema version, kept here with the names so that the pipeline can key prepare stages on
#: it without importing pyarrow (the columns are described in :mod:`conquer.data.cache`).
#: 2: the side files are ``_``-prefixed, so the split folder is a parquet dataset of its shards.
#: 3: points, voxel features and voxel coordinates are lists of structs (a column per field).
SCHEMA_VERSION = 3

#: The manifest of an unsharded prepare; ``--shard i/n`` writes :func:`manifest_name` ones.
MANIFEST = "_manifest.json"
MANIFEST_GLOB = "_manifest*.json"
#: The GT database folder (train splits), one parquet per segment.
GT_DATABASE_DIR = "_gt_database"
#: What caches of schema version 1 named them (before the split folder was a dataset).
LEGACY_MANIFEST_GLOB = "manifest*.json"
LEGACY_GT_DATABASE_DIR = "gt_database"


def gt_database_file(split_dir: Path, segment: str) -> Path:
    """A segment's GT-database file in a train split."""
    return Path(split_dir) / GT_DATABASE_DIR / f"{segment}.parquet"


def manifest_name(shard: tuple[int, int] | None) -> str:
    """The manifest file of a prepare run over all segments, or over shard ``i`` of ``n``."""
    return MANIFEST if shard is None else f"_manifest-shard{shard[0]}of{shard[1]}.json"


def is_split_dir(path: Path) -> bool:
    """Whether ``path`` holds a prepared split (its manifests)."""
    return path.is_dir() and any(path.glob(MANIFEST_GLOB))


def is_legacy_split_dir(path: Path) -> bool:
    """A split prepared by an older conquer (schema 1: ``manifest.json`` beside the shards)."""
    return path.is_dir() and not is_split_dir(path) and any(path.glob(LEGACY_MANIFEST_GLOB))
