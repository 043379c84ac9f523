"""README.md is a front door: short, and its quick start runs as written."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
MAX_LINES = 250


def _blocks(text: str) -> list[list[str]]:
    """The command lines of each ```bash block (comments and blank lines dropped)."""
    return [[line.split("  #")[0].strip() for line in block.splitlines()
             if line.strip() and not line.lstrip().startswith("#")]
            for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def _quick_start() -> list[str]:
    """The conquer commands of the quick start's block: the one that calls `conquer synth`."""
    blocks = [b for b in _blocks(README.read_text()) if any(line.startswith("conquer synth") for line in b)]
    assert len(blocks) == 1, "the README needs exactly one quick-start block with `conquer synth`"
    return blocks[0]


def test_the_readme_is_short_and_links_only_to_files_that_exist():
    text = README.read_text()
    assert len(text.splitlines()) <= MAX_LINES
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not target.startswith(("http://", "https://")):
            assert (REPO / target).exists(), target


def test_the_two_commands_are_the_makefiles_and_ci_runs_the_test_one():
    first = _blocks(README.read_text())[0]
    assert [line.split()[:2] for line in first] == [["make", "demo"], ["make", "test"]]
    assert "make test" in (REPO / ".ci" / "run").read_text().splitlines()


def test_every_quick_start_command_runs(tmp_path):
    commands = _quick_start()
    assert all(line.startswith("conquer ") for line in commands), commands
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for line in commands:
        argv = [sys.executable, "-m", "conquer_cli", "-q", *shlex.split(line)[1:]]
        proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-3000:]}"
    assert (tmp_path / "reports" / "qs" / "tables.md").exists()


def test_the_exit_code_table_is_the_clis_and_each_code_is_what_a_command_returns(tmp_path):
    from conquer_cli.exit_codes import EXIT_CODES

    rows = re.findall(r"^\| (\d+) \| (.+) \|$", README.read_text(), flags=re.M)
    assert {int(code): what for code, what in rows} == EXIT_CODES
    help_text = subprocess.run([sys.executable, "-m", "conquer_cli", "--help"], capture_output=True, text=True).stdout
    words = " ".join(help_text.split())  # the help wraps to the terminal's width
    assert all(f"{code} {what}" in words for code, what in EXIT_CODES.items())

    def rc(*argv: str) -> int:
        proc = subprocess.run([sys.executable, "-m", "conquer_cli", *argv], cwd=tmp_path, capture_output=True)
        return proc.returncode

    assert rc("configs") == 0
    assert rc("info", str(tmp_path / "no_such_split")) == 1
    assert rc("train", "--no-such-option") == 2
    # 130 / 143: tests/train/test_stop_signals.py (a training interrupted, then resumed).
