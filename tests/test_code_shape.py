"""The code's shape limits, kept from now on: short functions, short files, no import circle,
and a library that never imports the CLI. (Line length and import order: ruff, in `make test`.)"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("conquer", "conquer_cli", "benchmarks", "tests")
PACKAGES = ("conquer", "conquer_cli")
MAX_FUNCTION_LINES = 60  # from the def line to the last line (the signature counts, decorators do not)
#: A file over MAX_FILE_LINES says why in its docstring ("Over 400 lines because ..."); none over HARD_FILE_LINES.
MAX_FILE_LINES = 400
HARD_FILE_LINES = 450
REASON = "Over 400 lines because"
#: Functions allowed to be longer, each with its reason (keep it empty where possible).
LONG_FUNCTIONS: dict[str, str] = {}


def _sources(roots=ROOTS) -> list[Path]:
    return sorted(p for r in roots for p in (REPO / r).rglob("*.py") if ".venv" not in p.parts)


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (anywhere in it, lazy imports included). A
    ``from package import name`` counts as importing the submodule ``package.name`` when
    there is one, else the package."""
    files = {_module_name(p): p for p in _sources(PACKAGES)}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            graph[module].update(t for t in targets if t in files and t != module)
    return graph


def test_no_function_is_longer_than_the_limit():
    long = []
    for path in _sources():
        for fn in _functions(path):
            lines = fn.end_lineno - fn.lineno + 1
            where = f"{path.relative_to(REPO)}:{fn.lineno} {fn.name}"
            if lines > MAX_FUNCTION_LINES and f"{path.relative_to(REPO)}::{fn.name}" not in LONG_FUNCTIONS:
                long.append(f"{where} ({lines} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps): {long}"


def test_no_file_is_longer_than_the_limit():
    long = []
    for p in _sources():
        n = len(p.read_text().splitlines())
        reason = REASON in (ast.get_docstring(ast.parse(p.read_text())) or "")
        if n > HARD_FILE_LINES or (n > MAX_FILE_LINES and not reason):
            long.append(f"{p.relative_to(REPO)} ({n} lines{', reason given' if reason else ''})")
    assert not long, (f"files over {MAX_FILE_LINES} lines without {REASON!r} in their docstring, or over "
                      f"{HARD_FILE_LINES} (split them by concern): {long}")


def test_no_import_circle():
    try:
        graphlib.TopologicalSorter(import_graph()).prepare()
    except graphlib.CycleError as exc:
        pytest.fail(f"import circle: {' -> '.join(exc.args[1])}")


def test_the_library_does_not_import_the_cli():
    # conquer.__main__ is `python -m conquer`: the command's entry point, imported by nothing.
    up = sorted(f"{m} -> {t}" for m, ts in import_graph().items()
                if (m.startswith("conquer.") or m == "conquer") and m != "conquer.__main__"
                for t in ts if t.startswith("conquer_cli"))
    assert not up, f"library modules importing the CLI: {up}"


def test_the_checks_can_fail(tmp_path):
    """The graph sees a circle and a lazy import, and the length check counts a long function."""
    src = "\n".join(["def f():", *["    x = 1"] * (MAX_FUNCTION_LINES + 1)])
    (tmp_path / "m.py").write_text(src)
    assert max(fn.end_lineno - fn.lineno + 1 for fn in _functions(tmp_path / "m.py")) > MAX_FUNCTION_LINES
    graph = import_graph()
    assert "conquer_cli.app" in graph["conquer_cli.__main__"]
    assert "conquer.eval.evaluate" in graph["conquer.train.validation"]  # imported inside a function
    with pytest.raises(graphlib.CycleError):
        graphlib.TopologicalSorter({**graph, "conquer.errors": graph["conquer.errors"] | {"conquer_cli.app"}}).prepare()
