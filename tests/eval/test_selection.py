"""EvalConfig checks its own choices; `conquer eval` reports them as usage errors of its options."""

from __future__ import annotations

import dataclasses

import pytest

from conquer.errors import ConquerError
from conquer.eval.selection import EvalConfig, SelectionError
from conquer_cli.app import main

BAD_FIELDS = [
    ({"metrics_backend": "theirs"}, "metrics_backend", "must be ours or official, got 'theirs'"),
    ({"nms_mode": "2d"}, "nms_mode", "must be bev or 3d, got '2d'"),
    ({"nms_classes": ("ped", "bus")}, "nms_classes", "unknown class 'bus' (use veh, ped, cyc)"),
]


@pytest.mark.parametrize("fields, name, reason", BAD_FIELDS)
def test_eval_config_checks_its_choices(fields, name, reason):
    with pytest.raises(SelectionError) as exc:
        EvalConfig(**fields)
    assert isinstance(exc.value, ConquerError)
    assert (exc.value.field, exc.value.reason, str(exc.value)) == (name, reason, f"{name}: {reason}")
    with pytest.raises(SelectionError):
        dataclasses.replace(EvalConfig(), **fields)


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
