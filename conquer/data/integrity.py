"""Whether a prepared split's files are the bytes prepare wrote: each shard's and GT-database
file's sha256 against its manifest entry (``conquer info --verify``).

Reads catch damage page by page already (parquet page checksums, :mod:`conquer.data.cache`);
this reads every byte once, for a check before a long run or after copying a cache.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from conquer.data.cache import read_manifests
from conquer.data.layout import gt_database_file
from conquer.files import sha256_file


@dataclass
class Verification:
    """Files checked, and the damaged ones with what is wrong with each."""

    checked: int = 0
    damaged: list[tuple[Path, str]] = field(default_factory=list)

    def describe(self) -> str:
        if not self.damaged:
            return f"{self.checked} file(s) intact (sha256 as in the manifest)"
        return (f"{len(self.damaged)} of {self.checked} file(s) damaged: re-run `conquer prepare` on the split "
                "(it re-does each damaged segment)")


def entry_files(split_dir: Path, entry: dict) -> list[tuple[Path, str | None]]:
    """A manifest entry's files with the sha256 it records: the shard, and its GT-database file
    where the entry records that one's (train splits since the manifest did)."""
    files = [(split_dir / entry["file"], entry.get("sha256"))]
    if entry.get("gt_sha256"):
        files.append((gt_database_file(split_dir, entry["segment"]), entry["gt_sha256"]))
    return files


def verify_split(split_dir: str | Path) -> Verification:
    """Every shard (and GT-database file, where the manifest records its sha256) of the split."""
    split_dir = Path(split_dir)
    out = Verification()
    for manifest in read_manifests(split_dir):
        for entry in manifest.get("shards", {}).values():
            for path, want in entry_files(split_dir, entry):
                out.checked += 1
                if not path.exists():
                    out.damaged.append((path, "missing"))
                elif want is not None and sha256_file(path) != want:
                    out.damaged.append((path, "sha256 differs from the manifest's"))
    return out
