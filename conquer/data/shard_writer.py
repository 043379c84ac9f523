"""Writing one cache shard (or GT-database file): row groups streamed into a hidden temp file,
renamed over the target only when complete, with the encodings and page checksums the
readers rely on (:mod:`conquer.data.cache` reads them)."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from conquer.files import commit, temp_path


def _float_leaves(schema: pa.Schema) -> list[str]:
    """Parquet leaf paths (``points.list.element.x``, ``gt_boxes.list.element.list.element``) of the
    float32 columns of ``schema``."""
    out = []
    for f in schema:
        t, path = f.type, f.name
        while pa.types.is_list(t) or pa.types.is_fixed_size_list(t):
            path, t = f"{path}.list.element", t.value_type  # pyarrow writes list items as "element"
        leaves = [(f"{path}.{c.name}", c.type) for c in t] if pa.types.is_struct(t) else [(path, t)]
        out += [p for p, leaf in leaves if pa.types.is_float32(leaf)]
    return out


class AtomicParquetWriter:
    """Stream row groups into a hidden temp file beside ``path``; renamed to ``path`` on success only."""

    def __init__(self, path: Path, schema: pa.Schema, metadata: dict[bytes, bytes], compression_level: int = 3):
        self.path = Path(path)
        self.tmp = temp_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = pq.ParquetWriter(
            self.tmp,
            schema.with_metadata(metadata),
            compression="zstd",
            compression_level=compression_level,
            # Point and voxel arrays are high-entropy floats: dictionaries and min/max
            # statistics cost most of the write time and buy nothing for them.
            use_dictionary=["frame_id", "segment"],
            write_statistics=["frame_id", "segment", "timestamp_micros"],
            # BYTE_STREAM_SPLIT groups the floats' bytes by significance, which zstd then finds
            # (measured on a full-resolution frame: points 5.53 -> 4.79 MiB, read 25 % faster). An
            # encoding, not a column change: every parquet reader decodes it.
            use_byte_stream_split=_float_leaves(schema),
            # A CRC32 per page: a flipped byte fails the read (see CacheSplit) instead of being
            # read back as other values (ZSTD frames of float data decode from damaged bytes).
            write_page_checksum=True,
        )
        self.rows = 0

    def write(self, table: pa.Table) -> None:
        self._writer.write_table(table, row_group_size=max(len(table), 1))
        self.rows += len(table)

    def close(self) -> None:
        self._writer.close()
        commit(self.tmp, self.path, fsync=True)

    def abort(self) -> None:
        try:
            self._writer.close()
        finally:
            self.tmp.unlink(missing_ok=True)
