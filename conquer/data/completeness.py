"""Whether a prepared split is whole: every shard of its plan prepared to the end.

``conquer prepare --shard i/n`` writes ``_manifest-shard{i}of{n}.json``, which records the
plan (``shard_plan``: ``[i, n]``) and, once the run has gone through every segment of its
shard, ``complete: true``. A split is partial when a shard of a plan has no manifest, or a
manifest that never completed (the run was cut short). Manifests of older versions, without
these keys, read as complete: nothing says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from conquer.data.cache import read_manifests
from conquer.errors import ConquerError


@dataclass
class Completeness:
    """A split's shard plans and what is missing from them."""

    plans: dict[int, set[int]] = field(default_factory=dict)  # n -> the shard indices with a manifest
    unfinished: list[str] = field(default_factory=list)  # "i/n" (or "all") of manifests never completed
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, why) of segments skipped as corrupt
    #: Per skipped file, its intact frames (absent from manifests of older runs).
    skipped_frames: dict[str, int] = field(default_factory=dict)

    @property
    def missing(self) -> list[str]:
        """``i/n`` of every shard of a plan without a manifest."""
        return [f"{i}/{n}" for n, have in sorted(self.plans.items()) for i in range(n) if i not in have]

    @property
    def whole(self) -> bool:
        return not self.missing and not self.unfinished

    def describe(self) -> str:
        """``complete`` / ``1 of 2 shards prepared (missing: 1/2)`` / ``... unfinished: 0/2``."""
        if self.whole:
            done = ", ".join(f"{n} of {n} shards" for n in sorted(self.plans) if n > 1)
            return "complete" + (f" ({done})" if done else "")
        parts = [f"{len(have)} of {n} shards prepared" for n, have in sorted(self.plans.items()) if n > 1]
        if self.missing:
            parts.append(f"missing: {', '.join(self.missing)}")
        if self.unfinished:
            parts.append(f"unfinished (running or cut short): {', '.join(self.unfinished)}")
        return "; ".join(parts)


def completeness(split_dir: str | Path) -> Completeness:
    """What a split's manifests say of its shard plans."""
    out = Completeness()
    for m in read_manifests(Path(split_dir)):
        i, n = m.get("shard_plan") or (0, 1)
        out.plans.setdefault(n, set()).add(i)
        if m.get("complete") is False:
            out.unfinished.append("all" if n == 1 else f"{i}/{n}")
        for entry in m.get("skipped", []):
            out.skipped.append((entry[0], entry[1]))
            if len(entry) > 2:
                out.skipped_frames[entry[0]] = entry[2]
    return out


def require_whole(split_dir: str | Path, allow_partial: bool, what: str) -> None:
    """Refuse a partial split (``what``: the option that named it) unless ``allow_partial``."""
    c = completeness(split_dir)
    if not c.whole and not allow_partial:
        raise ConquerError(f"{what} {split_dir} is partial: {c.describe()}; prepare the rest "
                           f"(`conquer prepare ... --shard i/n`), or pass --allow-partial to use it as it is")
