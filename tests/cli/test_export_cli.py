"""`conquer export` as a user runs it: exit codes, the output file, one-line errors."""

from __future__ import annotations

import pyarrow.parquet as pq

from conquer.wod.submission_protos import Objects
from tests.cli.test_cli import _one_line_error, conquer
from tests.eval.test_export import make_predictions


def test_export_wod_bin(tmp_path):
    table = make_predictions(n=6)
    pq.write_table(table, tmp_path / "p.parquet")
    out = tmp_path / "sub" / "p.bin"
    proc = conquer("export", "--predictions", str(tmp_path / "p.parquet"), "--format", "wod-bin", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "wrote 6 objects" in proc.stdout and str(out) in proc.stdout
    msg = Objects()
    msg.ParseFromString(out.read_bytes())
    assert len(msg.objects) == 6
    assert [o.object.type for o in msg.objects] == table.column("label").to_pylist()
    # --format defaults to wod-bin; --quiet prints nothing.
    proc = conquer("--quiet", "export", "--predictions", str(tmp_path / "p.parquet"), "--out", str(tmp_path / "q.bin"))
    assert proc.returncode == 0 and proc.stdout == ""
    assert (tmp_path / "q.bin").read_bytes() == out.read_bytes()


def test_export_errors(tmp_path):
    pq.write_table(make_predictions(), tmp_path / "p.parquet")
    out = tmp_path / "o.bin"
    proc = conquer("export", "--predictions", str(tmp_path / "p.parquet"), "--format", "json", "--out", str(out))
    assert proc.returncode == 2 and "--format" in _one_line_error(proc) and "wod-bin" in proc.stderr
    proc = conquer("export", "--predictions", str(tmp_path / "p.parquet"))
    assert proc.returncode == 2 and "--out" in _one_line_error(proc)
    pq.write_table(make_predictions().drop(["label"]), tmp_path / "bad.parquet")
    proc = conquer("export", "--predictions", str(tmp_path / "bad.parquet"), "--out", str(out))
    assert proc.returncode == 1 and "lacks column(s) label" in _one_line_error(proc)
    assert not out.exists()


def test_export_in_help():
    proc = conquer("--help")
    assert proc.returncode == 0 and "export" in proc.stdout
    proc = conquer("export", "--help")
    assert proc.returncode == 0 and "create_submission" in proc.stdout and "metrics_pb2.Objects" in proc.stdout
