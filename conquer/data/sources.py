"""What ``conquer prepare`` converts: the segments of a WOD v1 folder (one ``.tfrecord`` each) or of
a WOD v2 root (one parquet file per component each), behind one interface.

A :class:`Source` is one segment: it counts and streams its frames as :class:`FrameData`
and describes its input files for the manifest (the resume compares that record).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar, get_args

from conquer.errors import ConquerError, DataError
from conquer.files import sha256_file
from conquer.wod import v2_reader
from conquer.wod.frame import FrameData, decode_frame, frame_key_labels
from conquer.wod.tfrecord import count_records, intact_records, read_records

SourceFormat = Literal["v1", "v2"]
T = TypeVar("T")
FORMATS: tuple[str, ...] = get_args(SourceFormat)


@dataclass(frozen=True)
class Source:
    """One input segment: a v1 ``.tfrecord`` (``path``) or a v2 segment (``path`` = the v2 root, ``name``)."""

    format: SourceFormat
    path: Path
    name: str  # the manifest's "source": the tfrecord's file name, or the v2 segment's context name

    @property
    def where(self) -> str:
        """The source as messages name it."""
        return str(self.path) if self.format == "v1" else f"{self.path} (v2 segment {self.name})"

    def _v2(self) -> v2_reader.V2Segment:
        return v2_reader.V2Segment(self.path, self.name)

    def files(self, with_labels: bool) -> dict[str, Path]:
        """The files this segment is read from (v1: ``{"tfrecord": path}``; v2: by component)."""
        if self.format == "v1":
            return {"tfrecord": self.path}
        return self._v2().files(with_labels)

    def intact_frames(self) -> int:
        """Frames a damaged segment still holds (v1: its intact records; v2: its
        frame count where the components can still be counted, else 0)."""
        if self.format == "v1":
            return intact_records(self.path)
        try:
            return v2_reader.count_frames(self._v2())
        except DataError:
            return 0

    def count_frames(self) -> int:
        if self.format == "v1":
            return count_records(self.path)
        return v2_reader.count_frames(self._v2())

    def _v1_records(self, decode: Callable[[bytes], T], stride: int = 1) -> Iterator[tuple[int, T]]:
        """``(frame index, decode(record))`` of every ``stride``-th record of the tfrecord; a DataError names
        the frame and its offset."""
        for index, (offset, record) in enumerate(read_records(self.path)):
            if index % stride:
                continue
            try:
                yield index, decode(record)
            except DataError as exc:
                raise DataError(f"frame {index}: {exc.reason}", self.path, offset) from None

    def frames(self, returns: Sequence[int], with_labels: bool, stride: int) -> Iterator[tuple[int, FrameData]]:
        """``(frame index, frame)`` of every ``stride``-th frame; DataError for damaged input."""
        if self.format == "v2":
            yield from v2_reader.iter_frames(self._v2(), returns, with_labels, stride)
            return
        yield from self._v1_records(lambda record: decode_frame(record, returns=returns), stride)

    def labels(self) -> Iterator[tuple[str, int, dict]]:
        """``(segment, timestamp, labels)`` of every frame (frames without labels included), the points
        never decoded: the arrays of :func:`conquer.wod.frame_labels`. DataError for damaged input."""
        if self.format == "v2":
            yield from ((self.name, ts, labels) for ts, labels in v2_reader.iter_labels(self._v2()))
            return
        yield from (key_labels for _, key_labels in self._v1_records(frame_key_labels))

    def record(self, with_labels: bool, checksums: bool) -> dict:
        """The manifest's description of the input: format, total size and, per file, its size (and sha256)."""
        files = self.files(with_labels)
        missing = [p for p in files.values() if not p.is_file()]
        if missing:
            raise DataError("input file missing", missing[0])
        described = {k: {"file": p.name, "size": p.stat().st_size, **({"sha256": sha256_file(p)} if checksums else {})}
                     for k, p in files.items()}
        return {"source_format": self.format, "source_size": sum(d["size"] for d in described.values()),
                "source_files": described}

    def unchanged(self, entry: dict, with_labels: bool) -> bool:
        """Whether a manifest entry was made from these very files (v1: same size; v2: same sizes and
        checksums of every component file)."""
        if entry.get("source") != self.name or entry.get("source_format", "v1") != self.format:
            return False
        if self.format == "v1":
            return self.path.is_file() and entry.get("source_size") == self.path.stat().st_size
        try:
            now = self.record(with_labels, checksums=False)["source_files"]
        except DataError:
            return False
        before = entry.get("source_files") or {}
        if {k: v["size"] for k, v in now.items()} != {k: v.get("size") for k, v in before.items()}:
            return False
        files = self.files(with_labels)
        return all(sha256_file(files[k]) == before[k].get("sha256") for k in files)


def find_sources(src: str | Path, fmt: str = "auto", with_labels: bool = True) -> list[Source]:
    """The segments of ``src``: a ``.tfrecord`` file, a folder of them (searched recursively) or a
    WOD v2 root (component folders); ``fmt`` "auto" tells them apart, "v1" / "v2" insists."""
    src = Path(src)
    if fmt not in ("auto", *FORMATS):
        raise ConquerError(f"--format must be auto, v1 or v2, got {fmt!r}")
    if not src.exists():
        raise ConquerError(f"input not found: {src}")
    if fmt == "v2" or (fmt == "auto" and src.is_dir() and v2_reader.is_v2_root(src)):
        if fmt == "auto" and any(src.rglob("*.tfrecord")):
            raise ConquerError(f"{src} holds both WOD v1 .tfrecord files and WOD v2 component folders: "
                               "pass --format v1 or --format v2")
        if not src.is_dir():
            raise ConquerError(f"--format v2 needs a WOD v2 root folder (lidar/, lidar_pose/, ...), got the file {src}")
        return [Source("v2", src, s.name) for s in v2_reader.find_v2_segments(src, with_labels)]
    if src.is_file():
        return [Source("v1", src, src.name)]
    files = sorted(p for p in src.rglob("*.tfrecord") if p.is_file())
    if not files:
        if v2_reader.is_v2_root(src):
            raise ConquerError(f"no .tfrecord files in {src}: it is a WOD v2 root (use --format v2, or auto)")
        raise ConquerError(f"no .tfrecord files and no WOD v2 component folders in {src}")
    return [Source("v1", f, f.name) for f in files]
