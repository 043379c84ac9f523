"""The CLI as a user meets it: help, one-line errors, exit codes, the synth -> prepare chain."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import typer

from conquer import __version__
from conquer_cli.app import app, hoist_global_flags

REPO = Path(__file__).resolve().parents[2]
TINY = str(REPO / "configs" / "voxel_detr_tiny.toml")


def conquer(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "conquer_cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def _one_line_error(proc: subprocess.CompletedProcess) -> str:
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in proc.stderr
    return lines[0]


def test_help_lists_stages():
    proc = conquer("--help")
    assert proc.returncode == 0
    for stage in ("synth", "prepare", "info", "eval", "export"):
        assert stage in proc.stdout
    assert "Examples" in conquer("prepare", "--help").stdout


def test_usage_errors_exit_2():
    proc = conquer("prepare", "a", "b")
    assert proc.returncode == 2 and "--split" in _one_line_error(proc)
    proc = conquer("prepare", "a", "b", "--split", "dev", "--config", TINY)
    assert proc.returncode == 2 and "train, val, test" in _one_line_error(proc)
    proc = conquer("prepare", "a", "b", "--split", "train", "--config", TINY, "--shard", "3/2")
    assert proc.returncode == 2 and "--shard" in _one_line_error(proc)
    proc = conquer("frobnicate")
    assert proc.returncode == 2 and "frobnicate" in _one_line_error(proc)
    proc = conquer("synth", "s", "--segments", "1", "--frames", "1", "--preset", "huge")
    assert proc.returncode == 2 and "must be one of tiny, demo" in _one_line_error(proc)


def test_global_flags_after_the_command(tmp_path):
    proc = conquer("eval", "-q")  # parsed: the command's own usage error, not "no such option"
    assert proc.returncode == 2 and "exactly one" in _one_line_error(proc)
    proc = conquer("info", str(tmp_path), "--debug")
    assert proc.returncode == 1 and "Traceback" in proc.stderr
    proc = conquer("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"conquer {__version__}"


@pytest.mark.parametrize("argv, hoisted", [
    (["eval", "-q", "--cache", "c"], ["-q", "eval", "--cache", "c"]),
    (["--debug", "train", "--name", "x", "--quiet"], ["--debug", "--quiet", "train", "--name", "x"]),
    (["report", "r", "--title", "-q", "--out", "o"], ["report", "r", "--title", "-q", "--out", "o"]),
    (["report", "r", "--title=-q", "--", "--debug"], ["report", "r", "--title=-q", "--", "--debug"]),
    (["-q", "--help"], ["-q", "--help"]),
    (["frobnicate", "-q"], ["frobnicate", "-q"]),
])
def test_hoist_global_flags(argv, hoisted):
    root = typer.main.get_command(app)
    assert hoist_global_flags(argv, root) == hoisted



@pytest.mark.parametrize("command", [["train", "--name", "x"], ["predict", "--checkpoint", "a", "--cache", "b",
                                     "--out", "c"], ["eval", "--predictions", "a", "--cache", "b"]])
def test_a_bad_device_is_a_usage_error_everywhere(command):
    """One check of the device name (the library's names), the same usage error in every command."""
    proc = conquer(*command, "--device", "gpu")
    assert proc.returncode == 2 and "must be auto, cpu or cuda, got 'gpu'" in _one_line_error(proc)

def test_runtime_errors_exit_1(tmp_path):
    proc = conquer("prepare", str(tmp_path / "missing"), str(tmp_path / "out"), "--split", "train", "--config", TINY)
    assert proc.returncode == 1 and "input not found" in _one_line_error(proc)
    bad = tmp_path / "bad.toml"
    bad.write_text("[voxel]\nvoxel_size = 'big'\n")
    (tmp_path / "raw").mkdir()
    proc = conquer("prepare", str(tmp_path / "raw"), str(tmp_path / "out"), "--split", "train", "--config", str(bad))
    assert proc.returncode == 1 and "voxel.voxel_size: expected a list" in _one_line_error(proc)
    proc = conquer("info", str(tmp_path / "raw"))
    assert proc.returncode == 1 and "not a prepared cache split" in _one_line_error(proc)
    v2 = tmp_path / "wod_v2" / "training"
    for component in ("lidar", "lidar_box", "vehicle_pose"):
        (v2 / component).mkdir(parents=True)
        (v2 / component / "10017090168044687777_6380_000_6400_000.parquet").write_bytes(b"")
    proc = conquer("prepare", str(v2), str(tmp_path / "out"), "--split", "training", "--config", TINY)
    line = _one_line_error(proc)
    assert proc.returncode == 1
    assert "WOD v2 root without the component folder(s) lidar_pose/, lidar_calibration/" in line


def test_debug_shows_traceback(tmp_path):
    proc = conquer("--debug", "info", str(tmp_path))
    assert proc.returncode == 1 and "Traceback" in proc.stderr


def test_synth_prepare_info_chain(tmp_path):
    raw, cache = tmp_path / "raw", tmp_path / "cache"
    proc = conquer("--quiet", "synth", str(raw), "--segments", "2", "--frames", "2", "--preset", "tiny", "--seed", "1")
    assert proc.returncode == 0, proc.stderr
    assert len(list(raw.glob("segment-*_with_camera_labels.tfrecord"))) == 2
    # WOD's split name, the cache's folder name.
    args = ["prepare", str(raw), str(cache), "--split", "training", "--config", TINY, "--workers", "2"]
    proc = conquer(*args)
    assert proc.returncode == 0, proc.stderr
    assert "prepared 2 segments, 4 frames" in proc.stdout and "GT database" in proc.stdout
    assert [p.name for p in cache.iterdir()] == ["train"]
    proc = conquer("info", str(cache))
    assert proc.returncode == 1 and f"{cache} is a cache root: give a split folder: {cache / 'train'}" in (
        _one_line_error(proc))
    proc = conquer(*args)
    assert proc.returncode == 0 and "nothing to do" in proc.stdout
    proc = conquer("info", str(cache / "train"))
    assert proc.returncode == 0 and "4 frames" in proc.stdout and "Vehicle" in proc.stdout
    # Another voxel config is refused before any work, with how to rebuild.
    proc = conquer(*args[:-4], "--config", str(REPO / "configs" / "voxel_detr_wod.toml"))
    assert proc.returncode == 1 and "--overwrite" in _one_line_error(proc)


def test_skip_corrupt_summary(tmp_path):
    raw, cache = tmp_path / "raw", tmp_path / "cache"
    assert conquer("-q", "synth", str(raw), "--segments", "1", "--frames", "2", "--preset", "tiny").returncode == 0
    (raw / "broken.tfrecord").write_bytes(b"\x00" * 64)
    base = ["prepare", str(raw), str(cache), "--split", "val", "--config", TINY, "--workers", "1"]
    proc = conquer(*base)
    assert proc.returncode == 1 and "broken.tfrecord at byte 0" in _one_line_error(proc)
    proc = conquer(*base, "--skip-corrupt")
    assert proc.returncode == 0 and "skipped 1 corrupt segment" in proc.stdout and "broken.tfrecord" in proc.stdout
    assert "the 0 intact frame(s) in them" in proc.stdout  # no intact record in it


def test_skip_corrupt_counts_the_frames_a_damaged_file_held(tmp_path):
    """A segment of 3 frames cut inside its third: the summary and `conquer info` say its 2 intact
    frames are not in the cache."""
    from conquer.wod.tfrecord import read_records

    raw, cache = tmp_path / "raw", tmp_path / "cache"
    assert conquer("-q", "synth", str(raw), "--segments", "2", "--frames", "3", "--preset", "tiny").returncode == 0
    victim = sorted(raw.glob("*.tfrecord"))[0]
    last = [offset for offset, _ in read_records(victim)][-1]
    victim.write_bytes(victim.read_bytes()[: last + 20])
    proc = conquer("prepare", str(raw), str(cache), "--split", "val", "--config", TINY, "--workers", "1",
                   "--skip-corrupt")
    assert proc.returncode == 0, proc.stderr
    assert "the 2 intact frame(s) in them are not in the cache (3 frames are)" in proc.stdout, proc.stdout
    assert "truncated TFRecord" in proc.stdout and "(2 intact frames)" in proc.stdout
    shown = conquer("info", str(cache / "val"))
    assert shown.returncode == 0 and "(2 intact frames, not cached)" in shown.stdout, shown.stdout


@pytest.mark.parametrize("entry", [["-m", "conquer_cli"], ["-c", "from conquer_cli.app import main; main()"]])
def test_entry_points(entry):
    proc = subprocess.run([sys.executable, *entry, "--help"], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0 and "prepare" in proc.stdout


def test_eval_command(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from conquer.box_table import BOX_COLUMNS, write_ground_truth
    from tests.support.stress_frames import random_frames

    d = random_frames(30, seed=2)
    fids = [f"s/{i}" for i in range(30)]
    write_ground_truth(
        pa.table({"frame_id": [fids[i] for i in d["gt_frame"]],
                  **{c: d["gt_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                  "label": d["gt_type"], "num_points": d["gt_num_points"], "difficulty": d["gt_difficulty"]}),
        fids, tmp_path / "gt.parquet",
    )
    pq.write_table(pa.table({"frame_id": [fids[i] for i in d["pd_frame"]],
                             **{c: d["pd_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                             "score": d["pd_score"], "label": d["pd_type"]}), tmp_path / "p.parquet")
    base = ["eval", "--predictions", str(tmp_path / "p.parquet"), "--ground-truth", str(tmp_path / "gt.parquet")]
    proc = conquer(*base, "--nms", "ped,cyc", "--out", str(tmp_path / "ev"))
    assert proc.returncode == 0, proc.stderr
    assert "LEVEL_2 AP/APH" in proc.stdout and "duplicate FP/scene" in proc.stdout
    assert (tmp_path / "ev" / "score0.1" / "metrics.json").exists()
    assert (tmp_path / "ev" / "score0.1+nms-ped-cyc-score0.1" / "predictions.parquet").exists()
    proc = conquer(*base, "--nms", "ped,bus")
    assert proc.returncode == 2 and "--nms" in _one_line_error(proc)
    proc = conquer(*base, "--cache", str(tmp_path))
    assert proc.returncode == 2 and "exactly one" in _one_line_error(proc)
    proc = conquer("eval", "--predictions", str(tmp_path / "missing.parquet"),
                   "--ground-truth", str(tmp_path / "gt.parquet"))
    assert proc.returncode == 1 and "not found" in _one_line_error(proc)


def test_python_m_conquer_is_the_conquer_command():
    import subprocess
    import sys

    for argv in (["--version"], ["configs"]):
        direct = subprocess.run([sys.executable, "-m", "conquer_cli", *argv], capture_output=True, text=True)
        module = subprocess.run([sys.executable, "-m", "conquer", *argv], capture_output=True, text=True)
        assert module.returncode == direct.returncode == 0 and module.stdout == direct.stdout, module.stderr


def test_shell_completion_is_installable():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "conquer", "--show-completion", "bash"], capture_output=True,
                          text=True)
    assert proc.returncode == 0 and "_conquer_completion" in proc.stdout, proc.stderr


def test_eval_of_objects_files_imports_no_torch(tmp_path, tiny_segments):
    """`conquer eval` of WOD Objects files against WOD segments, NMS included, never imports torch or
    spconv, nor scipy where the compiled kernels are built (~0.4 s of a WOD-val eval); a damaged .bin is
    one line naming the byte."""
    import pyarrow as pa

    from conquer.data.sources import find_sources
    from conquer.frame_id import make_frame_id
    from tests.support.objects_files import write_objects

    rows = []
    for segment, ts, labels in (x for s in find_sources(tiny_segments[0].parent) for x in s.labels()):
        for box, label in zip(labels["boxes"], labels["label"]):
            rows.append({"frame_id": make_frame_id(segment, ts), **dict(zip(
                ("x", "y", "z", "length", "width", "height", "heading"), map(float, box))),
                "label": int(label), "score": 0.9})
    table = pa.Table.from_pylist(rows)
    write_objects(table.slice(0, len(rows) // 2), tmp_path / "a.bin")
    write_objects(table.slice(len(rows) // 2), tmp_path / "b.bin")
    probe = ("import sys, atexit; atexit.register(lambda: print('imported:', sorted(m for m in ('torch', 'spconv', "
             "'scipy') if m in sys.modules))); from conquer_cli.app import main; main()")
    proc = subprocess.run(
        [sys.executable, "-c", probe, "eval", "--predictions", str(tmp_path / "a.bin"), "--predictions",
         str(tmp_path / "b.bin"), "--ground-truth", str(tiny_segments[0].parent), "--nms", "ped,cyc",
         "--out", str(tmp_path / "ev")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    import conquer.eval.crowd_matching as crowds

    imported = proc.stdout.split("imported: ")[-1].strip()
    assert imported == "[]" or (crowds._KERNEL is None and imported == "['scipy']"), imported
    assert "Vehicle 1.0000/1.0000" in proc.stdout  # the labels themselves, scored against themselves
    (tmp_path / "cut.bin").write_bytes((tmp_path / "a.bin").read_bytes()[:-3])
    proc = conquer("eval", "--predictions", str(tmp_path / "cut.bin"), "--ground-truth", str(tiny_segments[0].parent))
    assert proc.returncode == 1 and "truncated" in _one_line_error(proc)
