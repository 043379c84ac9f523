from __future__ import annotations

import pytest

from conquer.errors import DataError
from conquer.wod.tfrecord import RecordWriter, count_records, encode_record, masked_crc32c, read_records


def _write(path, records):
    with RecordWriter(path) as w:
        for r in records:
            w.write(r)
    return path


def test_round_trip_and_offsets(tmp_path):
    records = [b"", b"a", b"hello world" * 100, bytes(range(256))]
    path = _write(tmp_path / "x.tfrecord", records)
    got = list(read_records(path))
    assert [r for _, r in got] == records
    offsets = [o for o, _ in got]
    assert offsets[0] == 0
    assert offsets[1] == 16 + len(records[0])
    assert count_records(path) == len(records)


def test_masked_crc_known_value():
    # CRC32C("123456789") is the standard check value 0xE3069283; TFRecord masks it.
    crc = 0xE3069283
    assert masked_crc32c(b"123456789") == (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_bad_data_crc_names_file_and_offset(tmp_path):
    path = tmp_path / "bad.tfrecord"
    first, second = encode_record(b"x" * 10), bytearray(encode_record(b"y" * 20))
    second[12 + 5] ^= 0xFF  # flip a data byte of the second record
    path.write_bytes(first + bytes(second))
    with pytest.raises(DataError) as info:
        list(read_records(path))
    assert info.value.offset == len(first)
    assert "data CRC" in str(info.value) and str(path) in str(info.value) and f"byte {len(first)}" in str(info.value)


def test_bad_length_crc(tmp_path):
    path = tmp_path / "bad.tfrecord"
    rec = bytearray(encode_record(b"abc"))
    rec[9] ^= 0x01
    path.write_bytes(encode_record(b"ok") + bytes(rec))
    with pytest.raises(DataError, match="corrupt TFRecord .length CRC"):
        list(read_records(path))


def test_truncated_file(tmp_path):
    path = tmp_path / "trunc.tfrecord"
    data = encode_record(b"a" * 100) + encode_record(b"b" * 100)
    path.write_bytes(data[:-30])
    got = []
    with pytest.raises(DataError, match="truncated") as info:
        for _, r in read_records(path):
            got.append(r)
    assert got == [b"a" * 100]  # the intact record before the damage is still read
    assert info.value.offset == 116


def test_truncated_header(tmp_path):
    path = tmp_path / "trunc.tfrecord"
    path.write_bytes(encode_record(b"a") + b"\x01\x02\x03")
    with pytest.raises(DataError, match="partial header"):
        list(read_records(path))


def test_not_a_tfrecord(tmp_path):
    path = tmp_path / "notes.tfrecord"
    path.write_text("this is a text file, long enough to have a header\n")
    with pytest.raises(DataError, match="not a TFRecord file") as info:
        list(read_records(path))
    assert info.value.offset == 0


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        list(read_records(tmp_path / "nope.tfrecord"))
    with pytest.raises(DataError, match="is a directory"):
        list(read_records(tmp_path))


def test_empty_file_has_no_records(tmp_path):
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    assert list(read_records(path)) == []


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "atomic.tfrecord"
    with pytest.raises(RuntimeError):
        with RecordWriter(path) as w:
            w.write(b"partial")
            raise RuntimeError("interrupted")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []
