"""WOD ``Objects`` files (serialized ``metrics_pb2.Objects``, the ``.bin`` of every WOD detector's
export and of the official metric's ground truth) read as columns, chunk by chunk.

:func:`read_objects` yields :class:`ObjectColumns` for successive parts of the file, reading
:data:`CHUNK_BYTES` at a time, so a file of any size is read in bounded memory. The columns are
those the detection metric reads (box, type, score, context name, timestamp, difficulty, number
of points, object id); everything else (metadata, camera boxes, ``overlap_with_nlz``, field 2
``no_label_zone_objects``) is skipped. Decoding is the compiled ``_objects_kernel.c`` where it is
built, else the protobuf library's parser with the fields copied out per object (the same columns,
~30x slower; the tests compare the two).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

#: Bytes read from the file per step (a chunk's objects are decoded at once).
CHUNK_BYTES = 32 * 1024 * 1024

# Bits of ObjectColumns.present.
PRESENT_LABEL, PRESENT_BOX, PRESENT_CONTEXT, PRESENT_TIMESTAMP, PRESENT_TYPE = 1, 2, 4, 8, 16

#: The version of ``_objects_kernel.c`` this module calls; a build of another version is not used.
KERNEL_VERSION = 3
try:
    import conquer.wod._objects_kernel as _KERNEL
except ImportError:  # not built (no C compiler at install): the protobuf library's parser
    _KERNEL = None
if getattr(_KERNEL, "VERSION", None) != KERNEL_VERSION:
    _KERNEL = None


class ObjectsFileError(ValueError):
    """A file that is not a well-formed ``Objects`` message (the message says where)."""


@dataclass
class ObjectColumns:
    """The objects of one part of a file, as columns [n]."""

    box: np.ndarray  # [n, 7] float64 x, y, z, length, width, height, heading
    score: np.ndarray  # [n] float32 (1.0 where the object has none, the proto's default)
    type: np.ndarray  # [n] int32 Label.Type
    difficulty: np.ndarray  # [n] int32 detection_difficulty_level (0 where unset)
    num_points: np.ndarray  # [n] int32 num_lidar_points_in_box (0 where unset)
    timestamp: np.ndarray  # [n] int64 frame_timestamp_micros
    present: np.ndarray  # [n] uint8 PRESENT_* bits
    context: pa.StringArray  # [n] context_name
    id: pa.StringArray  # [n] object.id

    def __len__(self) -> int:
        return len(self.score)


def kernel_built() -> bool:
    """Whether the compiled decoder is built and of this version."""
    return _KERNEL is not None


def _strings(offsets: bytearray, data: bytearray, n: int) -> pa.StringArray:
    arr = pa.StringArray.from_buffers(n, pa.py_buffer(offsets), pa.py_buffer(data))
    try:
        arr.validate(full=True)  # UTF-8, as protobuf requires of a string field
    except pa.ArrowInvalid:
        raise ObjectsFileError("a context_name or object id is not UTF-8") from None
    return arr


def _from_kernel(parts: tuple) -> ObjectColumns:
    n = parts[1]
    box, score, kind, diff, npts, ts, present, ctx_off, ctx, id_off, ids = parts[2:]
    return ObjectColumns(
        box=np.frombuffer(box, np.float64).reshape(n, 7), score=np.frombuffer(score, np.float32),
        type=np.frombuffer(kind, np.int32), difficulty=np.frombuffer(diff, np.int32),
        num_points=np.frombuffer(npts, np.int32), timestamp=np.frombuffer(ts, np.int64),
        present=np.frombuffer(present, np.uint8), context=_strings(ctx_off, ctx, n), id=_strings(id_off, ids, n))


def _varint(data: bytes | memoryview, pos: int) -> tuple[int, int] | None:
    """(value, next position) of the varint at ``pos``; None when it runs past the end."""
    value, shift = 0, 0
    while pos < len(data) and shift < 70:
        b = data[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7
    if shift >= 70:
        raise ObjectsFileError(f"byte {pos}: a varint over 10 bytes")
    return None


def _records(data: memoryview, final: bool) -> tuple[list[tuple[int, int, int]], int]:
    """The top-level field-1 records [(start, body start, end)] to the last complete one, and its end."""
    out, pos, end = [], 0, 0
    while pos < len(data):
        key = _varint(data, pos)
        if key is None:
            break
        field, wire = key[0] >> 3, key[0] & 7
        if field == 0 or wire in (3, 4, 6, 7) or (field == 1 and wire != 2):
            raise ObjectsFileError(f"byte {pos}: not an Objects record (bad field key)")
        p = body = key[1]
        if wire == 0:
            v = _varint(data, p)
            nxt = None if v is None else v[1]
        elif wire == 2:
            v = _varint(data, p)
            body = None if v is None else v[1]
            nxt = None if v is None or v[1] + v[0] > len(data) else v[1] + v[0]
        else:
            nxt = p + (8 if wire == 1 else 4)
            nxt = None if nxt > len(data) else nxt
        if nxt is None:
            break
        if field == 1:
            out.append((pos, body, nxt))
        pos = end = nxt
    if final and end < len(data):
        raise ObjectsFileError(f"byte {end}: the last record runs past the end of the file "
                               f"({len(data)} bytes): truncated")
    return out, end


def _from_protobuf(data: memoryview, final: bool, first: int) -> tuple[ObjectColumns, int]:
    """The kernel's columns through the protobuf library: ``Objects`` parsed from the records, fields
    copied per object (proto semantics are the library's own)."""
    from google.protobuf.message import DecodeError

    from conquer.wod.submission_protos import Object, Objects

    records, end = _records(data, final)
    try:
        objs = Objects.FromString(bytes(data[:end])).objects
    except DecodeError:
        for k, (a, body, b) in enumerate(records):  # which object: parse them one by one
            try:
                Object.FromString(bytes(data[body:b]))
            except DecodeError:
                raise ObjectsFileError(f"object {first + k} (byte {a}): malformed") from None
        raise ObjectsFileError("byte 0: malformed") from None
    n = len(objs)
    box = np.array([(b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading)
                    for b in (o.object.box for o in objs)], np.float64).reshape(n, 7)
    bits = ((PRESENT_CONTEXT, "context_name"), (PRESENT_TIMESTAMP, "frame_timestamp_micros"))
    present = np.array([
        (o.HasField("object") and PRESENT_LABEL) | (o.object.HasField("box") and PRESENT_BOX)
        | (o.object.HasField("type") and PRESENT_TYPE) | sum(bit for bit, f in bits if o.HasField(f))
        for o in objs], np.uint8)
    cols = ObjectColumns(
        box=box, score=np.array([o.score for o in objs], np.float32),
        type=np.array([o.object.type for o in objs], np.int32),
        difficulty=np.array([o.object.detection_difficulty_level for o in objs], np.int32),
        num_points=np.array([o.object.num_lidar_points_in_box for o in objs], np.int32),
        timestamp=np.array([o.frame_timestamp_micros for o in objs], np.int64), present=present,
        context=pa.array([o.context_name for o in objs], pa.string()),
        id=pa.array([o.object.id for o in objs], pa.string()))
    return cols, end


def _decode(data: memoryview, final: bool, first: int) -> tuple[ObjectColumns, int]:
    """The complete records of ``data`` as columns, and the byte after the last of them."""
    if _KERNEL is None:
        return _from_protobuf(data, final, first)
    try:
        parts = _KERNEL.decode(data, final)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("object "):  # the kernel counts from this chunk's first object
            k, rest = msg[len("object "):].split(" ", 1)
            msg = f"object {first + int(k)} {rest}"
        raise ObjectsFileError(msg) from None
    return _from_kernel(parts), parts[0]


def read_objects(path: str | Path, chunk_bytes: int = CHUNK_BYTES) -> Iterator[ObjectColumns]:
    """The objects of an ``Objects`` file, in file order, as columns of successive parts.

    Raises :class:`ObjectsFileError` (with the object's index and byte offset where one is to
    blame) for a malformed or truncated file; ``OSError`` as reading raises it.
    """
    path = Path(path)
    first = 0  # objects yielded so far
    offset = 0  # the file offset of buf[0]
    buf = b""
    with path.open("rb") as fh:
        while True:
            more = fh.read(chunk_bytes)
            final = not more
            buf = buf + more if buf else more
            view = memoryview(buf)
            try:
                cols, end = _decode(view, final, first)
            except ObjectsFileError as exc:
                raise ObjectsFileError(_shift_bytes(str(exc), offset)) from None
            if len(cols):
                yield cols
                first += len(cols)
            if final:
                return
            offset += end
            buf = bytes(view[end:])


def _shift_bytes(message: str, offset: int) -> str:
    """A decoder message's 'byte K' as the file offset (the decoder counts within its buffer)."""
    import re

    return re.sub(r"byte (\d+)", lambda m: f"byte {int(m.group(1)) + offset}", message)
