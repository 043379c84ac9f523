"""EvalConfig and its Selection check their own choices; `conquer eval` reports them as usage errors of its
options. A Selection round-trips through metrics.json's dict, and reads older metrics as the defaults they ran with."""

from __future__ import annotations

import dataclasses

import pytest

from conquer.errors import ConquerError
from conquer.eval.selection import SCORE_01_NMS_PED_CYC, TOP_300, EvalConfig, Selection, SelectionError
from conquer_cli.app import main

BAD_FIELDS = [
    ({"metrics_backend": "theirs"}, "metrics_backend", "must be ours or official, got 'theirs'"),
    ({"nms_mode": "2d"}, "nms_mode", "must be bev or 3d, got '2d'"),
    ({"nms_classes": ("ped", "bus")}, "nms_classes", "unknown class 'bus' (use veh, ped, cyc)"),
]


@pytest.mark.parametrize("fields, name, reason", BAD_FIELDS)
def test_eval_config_checks_its_choices(fields, name, reason):
    cls = EvalConfig if name == "metrics_backend" else Selection
    with pytest.raises(SelectionError) as exc:
        cls(**fields)
    assert isinstance(exc.value, ConquerError)
    assert (exc.value.field, exc.value.reason, str(exc.value)) == (name, reason, f"{name}: {reason}")
    with pytest.raises(SelectionError):
        dataclasses.replace(cls(), **fields)


@pytest.mark.parametrize("sel", [Selection(), TOP_300, SCORE_01_NMS_PED_CYC, Selection(
    score_threshold=0.2, nms_classes=("veh",), nms_iou_threshold=0.5, nms_score_threshold=0.3, nms_mode="3d",
    top_n=100, max_range=100.5)])
def test_a_selection_round_trips_through_its_metrics_dict(sel):
    assert Selection.from_dict(sel.to_dict()) == sel
    assert Selection.from_dict(sel.to_dict()).variant_name() == sel.variant_name()


def test_the_nms_settings_count_only_with_nms_classes():
    # Without NMS classes two selections differing only in unused NMS settings are one selection.
    assert Selection(nms_iou_threshold=0.3) == Selection()
    assert Selection(nms_classes=("ped",), nms_iou_threshold=0.3) != Selection(nms_classes=("ped",))
    assert SCORE_01_NMS_PED_CYC.without_nms() == Selection()
    # metrics.json of an older version (no NMS settings): the defaults it ran with.
    old = {"score_threshold": 0.1, "nms_classes": ["ped", "cyc"], "top_n": None}
    assert Selection.from_dict(old) == SCORE_01_NMS_PED_CYC


@pytest.mark.parametrize("args, option, reason", [
    (["--metrics", "theirs"], "--metrics", "must be ours or official, got 'theirs'"),
    (["--nms-mode", "2d"], "--nms-mode", "must be bev or 3d, got '2d'"),
    # Several bad options: the first of EvalConfig's own checks is reported.
    (["--nms-mode", "2d", "--metrics", "theirs", "--nms", "bus"], "--metrics", "must be ours or official"),
])
def test_cli_reports_them_as_usage_errors(args, option, reason, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--predictions", str(tmp_path / "p.parquet"), "--ground-truth", str(tmp_path / "gt.parquet"),
              *args])
    assert exc.value.code == 2
    assert f"Invalid value for {option}: {reason}" in capsys.readouterr().err


def test_the_official_backend_says_how_to_get_the_reference_environment(monkeypatch, tmp_path):
    from conquer.errors import ConquerError
    from conquer.eval.official_backend import reference_python

    monkeypatch.setenv("CONQUER_REFERENCE_PYTHON", str(tmp_path / "no" / "python"))
    with pytest.raises(ConquerError) as info:
        reference_python()
    assert "make reference-env" in str(info.value) and "CONQUER_REFERENCE_PYTHON" in str(info.value)
