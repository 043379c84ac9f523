"""WOD ``Objects`` files (serialized ``metrics_pb2.Objects``, the ``.bin`` of every WOD detector's
export and of the official metric's ground truth) read as columns, chunk by chunk.

:func:`read_objects` yields :class:`ObjectColumns` for successive parts of the file, reading
:data:`CHUNK_BYTES` at a time, so a file of any size is read in bounded memory. The columns are
those the detection metric reads (box as float32, type, score, difficulty, number of points, object
id; context name and timestamp once per run of a frame's objects); everything else (metadata, camera
boxes, ``overlap_with_nlz``, field 2 ``no_label_zone_objects``) is skipped. Decoding is the compiled
``_objects_kernel.c`` where it is built, else the protobuf library's parser with the fields copied out
per object (the same columns, ~30x slower; the tests compare the two).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

#: Bytes read from the file per step (a chunk's objects are decoded at once).
CHUNK_BYTES = 32 * 1024 * 1024

# Bits of ObjectColumns.present.
PRESENT_LABEL, PRESENT_BOX, PRESENT_CONTEXT, PRESENT_TIMESTAMP, PRESENT_TYPE = 1, 2, 4, 8, 16

#: The version of ``_objects_kernel.c`` this module calls; a build of another version is not used.
KERNEL_VERSION = 4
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
    """The objects of one part of a file, as columns [n]; their frames per run [r] (a run: consecutive
    objects of one context name and timestamp, as detectors write a frame's objects together)."""

    box: np.ndarray  # [n, 7] float32 x, y, z, length, width, height, heading (the proto's doubles, rounded)
    score: np.ndarray  # [n] float32 (1.0 where the object has none, the proto's default)
    type: np.ndarray  # [n] int32 Label.Type
    difficulty: np.ndarray  # [n] int32 detection_difficulty_level (0 where unset)
    num_points: np.ndarray  # [n] int32 num_lidar_points_in_box (0 where unset)
    present: np.ndarray  # [n] uint8 PRESENT_* bits
    run_start: np.ndarray  # [r + 1] int64: run k is objects run_start[k]:run_start[k + 1]
    run_timestamp: np.ndarray  # [r] int64 frame_timestamp_micros
    run_context: pa.StringArray  # [r] context_name
    id: pa.StringArray | None  # [n] object.id (None where not read)

    def __len__(self) -> int:
        return len(self.score)

    @property
    def run_length(self) -> np.ndarray:
        """Objects per run [r] int64."""
        return np.diff(self.run_start)

    def run_of(self, row: int) -> int:
        """The run of object ``row``."""
        return int(np.searchsorted(self.run_start, row, side="right")) - 1

    @property
    def timestamp(self) -> np.ndarray:
        """frame_timestamp_micros per object [n] int64."""
        return np.repeat(self.run_timestamp, self.run_length)

    @property
    def context(self) -> pa.StringArray:
        """context_name per object [n]."""
        return self.run_context.take(pa.array(np.repeat(np.arange(len(self.run_timestamp)), self.run_length)))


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
    n, runs = parts[1], parts[2]
    box, score, kind, diff, npts, present, run_start, run_ts, ctx_off, ctx, id_off, ids = parts[3:]
    return ObjectColumns(
        box=np.frombuffer(box, np.float32).reshape(n, 7), score=np.frombuffer(score, np.float32),
        type=np.frombuffer(kind, np.int32), difficulty=np.frombuffer(diff, np.int32),
        num_points=np.frombuffer(npts, np.int32), present=np.frombuffer(present, np.uint8),
        run_start=np.frombuffer(run_start, np.int64), run_timestamp=np.frombuffer(run_ts, np.int64),
        run_context=_strings(ctx_off, ctx, runs), id=None if id_off is None else _strings(id_off, ids, n))


def _runs(context: pa.StringArray, timestamp: np.ndarray, present: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, pa.StringArray]:
    """(run_start, run_timestamp, run_context) of per-object frames, as the kernel cuts them."""
    n = len(timestamp)
    if not n:
        return np.zeros(1, np.int64), np.zeros(0, np.int64), pa.array([], pa.string())
    bits = present & (PRESENT_CONTEXT | PRESENT_TIMESTAMP)
    same = ((timestamp[1:] == timestamp[:-1]) & (bits[1:] == bits[:-1])
            & pc.equal(context[1:], context[:-1]).to_numpy(zero_copy_only=False))
    start = np.flatnonzero(np.r_[True, ~same])
    return np.r_[start, n].astype(np.int64), timestamp[start], context.take(pa.array(start))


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


def _from_protobuf(data: memoryview, final: bool, first: int, ids: bool) -> tuple[ObjectColumns, int]:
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
    # As the kernel rounds them (a C cast, as numpy's astype: to nearest).
    box = np.array([(b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading)
                    for b in (o.object.box for o in objs)], np.float64).reshape(n, 7)
    with np.errstate(over="ignore"):  # past float32's range: inf, refused by the eval as the kernel's
        box = box.astype(np.float32)
    bits = ((PRESENT_CONTEXT, "context_name"), (PRESENT_TIMESTAMP, "frame_timestamp_micros"))
    present = np.array([
        (o.HasField("object") and PRESENT_LABEL) | (o.object.HasField("box") and PRESENT_BOX)
        | (o.object.HasField("type") and PRESENT_TYPE) | sum(bit for bit, f in bits if o.HasField(f))
        for o in objs], np.uint8)
    run_start, run_ts, run_ctx = _runs(pa.array([o.context_name for o in objs], pa.string()),
                                       np.array([o.frame_timestamp_micros for o in objs], np.int64), present)
    cols = ObjectColumns(
        box=box, score=np.array([o.score for o in objs], np.float32),
        type=np.array([o.object.type for o in objs], np.int32),
        difficulty=np.array([o.object.detection_difficulty_level for o in objs], np.int32),
        num_points=np.array([o.object.num_lidar_points_in_box for o in objs], np.int32), present=present,
        run_start=run_start, run_timestamp=run_ts, run_context=run_ctx,
        id=pa.array([o.object.id for o in objs], pa.string()) if ids else None)
    return cols, end


def _decode(data: memoryview, final: bool, first: int, ids: bool) -> tuple[ObjectColumns, int]:
    """The complete records of ``data`` as columns, and the byte after the last of them."""
    if _KERNEL is None:
        return _from_protobuf(data, final, first, ids)
    try:
        parts = _KERNEL.decode(data, final, ids)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("object "):  # the kernel counts from this chunk's first object
            k, rest = msg[len("object "):].split(" ", 1)
            msg = f"object {first + int(k)} {rest}"
        raise ObjectsFileError(msg) from None
    return _from_kernel(parts), parts[0]


def read_objects(path: str | Path, chunk_bytes: int = CHUNK_BYTES, ids: bool = True) -> Iterator[ObjectColumns]:
    """The objects of an ``Objects`` file, in file order, as columns of successive parts.

    Raises :class:`ObjectsFileError` (with the object's index and byte offset where one is to
    blame) for a malformed or truncated file; ``OSError`` as reading raises it. ``ids=False`` leaves
    ``object.id`` unread (``id`` None): predictions' ids mean nothing to the metric.
    """
    path = Path(path)
    first = 0  # objects yielded so far
    offset = 0  # the file offset of buf[0]
    # One buffer read into again and again: fresh memory for every chunk costs a page fault per 4 KiB,
    # which at WOD-val scale took longer than the decoding.
    buf = bytearray(chunk_bytes)
    have = 0  # bytes of buf not decoded yet (a record the last chunk cut)
    with path.open("rb") as fh:
        while True:
            if have == len(buf):  # a record longer than the buffer: room for the rest of it
                buf.extend(bytes(len(buf)))
            with memoryview(buf) as room:
                got = fh.readinto(room[have:])
            final = not got
            with memoryview(buf)[:have + got] as view:
                try:
                    cols, end = _decode(view, final, first, ids)
                except ObjectsFileError as exc:
                    raise ObjectsFileError(_shift_bytes(str(exc), offset)) from None
            if len(cols):
                yield cols
                first += len(cols)
            if final:
                return
            offset += end
            have = have + got - end
            buf[:have] = buf[end:end + have]


def _shift_bytes(message: str, offset: int) -> str:
    """A decoder message's 'byte K' as the file offset (the decoder counts within its buffer)."""
    import re

    return re.sub(r"byte (\d+)", lambda m: f"byte {int(m.group(1)) + offset}", message)
