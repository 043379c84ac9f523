"""Pipelines in tests as `conquer run` drives them: the library's loader and runner handed the
CLI's own commands (and by default its in-process executor)."""

from __future__ import annotations

import os

import pytest
import typer

from conquer import pipeline
from conquer.pipeline import PipelineError
from conquer_cli.app import app
from conquer_cli.pipeline_cmd import command_tree, executor

ROOT_COMMAND = typer.main.get_command(app)
COMMANDS = command_tree(ROOT_COMMAND)
EXECUTE = executor(ROOT_COMMAND)


def load_pipeline(path):
    """The library's loader with the CLI's commands, as `conquer run` calls it."""
    return pipeline.load_pipeline(path, COMMANDS)


def run_pipeline(path, execute=EXECUTE, **kwargs):
    """The library's runner with the CLI's commands (and by default its in-process executor)."""
    return pipeline.run_pipeline(path, COMMANDS, execute, **kwargs)


def fails_before_running(tmp_path, text: str, message: str, monkeypatch) -> None:
    """The pipeline ``text`` fails with ``message`` and nothing ran or was written."""
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    ran = []
    with pytest.raises(PipelineError, match=message):
        run_pipeline(path, execute=ran.append, log=lambda m: None)
    assert not ran and sorted(os.listdir(tmp_path)) == ["bad.toml"]
