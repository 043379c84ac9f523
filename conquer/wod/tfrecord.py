"""TFRecord framing, read and write, with both CRCs checked.

Each record is::

    uint64 length | uint32 masked_crc32c(length) | data[length] | uint32 masked_crc32c(data)

(little endian). A damaged file raises :class:`~conquer.errors.DataError` naming the
file and the byte offset of the bad record.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import crc32c as _crc32c

from conquer.errors import DataError
from conquer.files import AtomicFile

_MASK_DELTA = 0xA282EAD8
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
# A Frame with five lidars is tens of MB; anything near this is a garbage length field.
MAX_RECORD_BYTES = 1 << 31


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC32C of ``data``."""
    crc = _crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def iter_records(stream: BinaryIO, name: str = "<stream>") -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte offset, record bytes)`` for every record of an open binary stream."""
    offset = 0
    while True:
        header = stream.read(12)
        if not header:
            return
        if len(header) < 12:
            raise DataError(f"truncated TFRecord: {len(header)}-byte partial header", name, offset)
        length_bytes = header[:8]
        (length,) = _U64.unpack(length_bytes)
        (length_crc,) = _U32.unpack_from(header, 8)
        if masked_crc32c(length_bytes) != length_crc:
            what = "not a TFRecord file" if offset == 0 else "corrupt TFRecord"
            raise DataError(f"{what} (length CRC mismatch)", name, offset)
        if length > MAX_RECORD_BYTES:
            raise DataError(f"corrupt TFRecord (record length {length})", name, offset)
        body = stream.read(length + 4)
        if len(body) < length + 4:
            raise DataError(
                f"truncated TFRecord: record of {length} bytes, file ends {len(body)} bytes into it", name, offset
            )
        data = body[:length]
        (data_crc,) = _U32.unpack_from(body, length)
        if masked_crc32c(data) != data_crc:
            raise DataError("corrupt TFRecord (data CRC mismatch)", name, offset)
        yield offset, data
        offset += 12 + length + 4


def read_records(path: str | Path) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte offset, record bytes)`` for each record of a TFRecord file, streaming."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise DataError("no such file", path) from None
    except IsADirectoryError:
        raise DataError("is a directory, not a TFRecord file", path) from None
    except PermissionError:
        raise DataError("permission denied", path) from None
    with f:
        yield from iter_records(f, str(path))


def intact_records(path: str | Path) -> int:
    """Records before the first damage of the framing (lengths and both CRCs checked): what a
    damaged file still holds (a record that frames well but does not decode counts)."""
    n = 0
    try:
        for _ in read_records(path):
            n += 1
    except (DataError, OSError):
        pass
    return n


def count_records(path: str | Path) -> int:
    """Number of records, from the length headers alone (no CRC checks; for progress bars)."""
    n = 0
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        pos = 0
        while pos + 12 <= size:
            f.seek(pos)
            (length,) = _U64.unpack(f.read(8))
            pos += 12 + length + 4
            if pos > size:
                break
            n += 1
    return n


def encode_record(data: bytes) -> bytes:
    """Frame one record."""
    length = _U64.pack(len(data))
    return length + _U32.pack(masked_crc32c(length)) + data + _U32.pack(masked_crc32c(data))


class RecordWriter(AtomicFile):
    """Write a TFRecord file atomically (a temp file beside it, renamed on close).

    Use as a context manager; if the block raises, the temporary file is removed and
    no partial file is left at ``path``.
    """

    def write(self, data: bytes) -> None:
        super().write(encode_record(data))

    def close(self) -> None:
        self.commit()
