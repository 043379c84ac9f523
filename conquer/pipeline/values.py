"""Pipeline values: ``[pipeline.values]`` (lists, constants, tables) and their ``{name}`` /
``{name.field}`` placeholders in a stage's options (the format: :mod:`conquer.pipeline`)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from conquer.pipeline.errors import PipelineError

_SCALARS = (bool, int, float, str)
#: ``{name}`` or ``{name.field}`` (a field of a table value).
PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)(?:\.([A-Za-z_][A-Za-z0-9_]*))?\}")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_NOT_IN_A_STAGE_NAME = re.compile(r"[\[\],=/@{}\s]")


@dataclass
class Values:
    """The pipeline's values: ``values[name]`` a list (``for_each`` expands over it) or a
    constant; a table value's names are its keys, and ``fields[name][key]`` each key's table."""

    values: dict[str, Any] = field(default_factory=dict)
    fields: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)


def as_list(value: Any) -> list:
    return value if isinstance(value, list) else [value]


def show(value: Any) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def _check_name_value(path: Path, name: str, v: Any) -> None:
    if not isinstance(v, _SCALARS):
        raise PipelineError(f"{path}: [pipeline.values] {name}: {v!r} is not a number, string or boolean")
    if isinstance(v, str) and (not v or _NOT_IN_A_STAGE_NAME.search(v)):
        raise PipelineError(f"{path}: [pipeline.values] {name}: {v!r} cannot be part of a stage name "
                            "(no spaces or any of [ ] , = / @ { }, not empty)")


def pipeline_values(path: Path, meta: Any) -> Values:
    """``[pipeline.values]``: name -> a non-empty list of distinct scalars, one scalar (a
    constant), or a table ``{value = {field = ...}}`` (its keys the values, each with fields)."""
    if not isinstance(meta, dict):
        raise PipelineError(f"{path}: [pipeline] must be a table")
    raw = meta.get("values", {})
    if not isinstance(raw, dict):
        raise PipelineError(f"{path}: [pipeline.values] must be a table of name = [values] (e.g. seed = [0, 1, 2])")
    out = Values()
    for name, vs in raw.items():
        if not _NAME.fullmatch(name):
            raise PipelineError(f"{path}: [pipeline.values] {name!r}: a name is letters, digits and _")
        if isinstance(vs, dict):
            if not vs:
                raise PipelineError(f"{path}: [pipeline.values.{name}] is empty: give it at least one value")
            for key, table in vs.items():
                _check_name_value(path, name, key)
                if not isinstance(table, dict):
                    raise PipelineError(f"{path}: [pipeline.values.{name}] {key}: expected a table of fields "
                                        f"(e.g. {key} = {{set = [...]}}), got {table!r}")
            out.values[name], out.fields[name] = list(vs), dict(vs)
            continue
        for v in as_list(vs):
            _check_name_value(path, name, v)
        if isinstance(vs, list):
            if not vs:
                raise PipelineError(f"{path}: [pipeline.values] {name} is an empty list: give it at least one value")
            shown = [show(v) for v in vs]
            if len(set(shown)) != len(shown):
                raise PipelineError(f"{path}: [pipeline.values] {name} lists a value twice: {vs}")
        out.values[name] = vs
    return out


def for_each(path: Path, name: str, over: Any, values: Values) -> list[str]:
    """The pipeline values a stage is expanded over (its ``for_each``), checked."""
    if over is None:
        return []
    over = as_list(over)
    known = ", ".join(values.values) or "none: add [pipeline.values]"
    for v in over:
        if not isinstance(v, str) or v not in values.values:
            raise PipelineError(f"{path}: stage {name!r}: for_each {v!r} is not a pipeline value (values: {known})")
        if not isinstance(values.values[v], list):
            raise PipelineError(f"{path}: stage {name!r}: for_each {v!r}: [pipeline.values] {v} is a single "
                                "value (a constant); for_each needs a list")
    if len(set(over)) != len(over):
        raise PipelineError(f"{path}: stage {name!r}: for_each names a value twice: {over}")
    return over


def substitute(path: Path, stage: str, option: str, value: Any, values: Values, bound: dict[str, Any]) -> Any:
    """``{name}`` / ``{name.field}`` in the strings of ``value``: the stage's own value (or a
    field of it), or a constant. A whole string that is one placeholder becomes the value itself."""
    if isinstance(value, list):
        out: list = []
        for v in value:
            got = substitute(path, stage, option, v, values, bound)
            # A whole "{name.field}" holding a list splices into the list it sits in.
            out += got if isinstance(got, list) and isinstance(v, str) and PLACEHOLDER.fullmatch(v) else [got]
        return out
    if not isinstance(value, str):
        return value

    def where(text: str) -> str:
        return f"{path}: stage {stage!r}: {option} = {value!r} uses {{{text}}}"

    def lookup(name: str, fld: str | None) -> Any:
        shown = name + (f".{fld}" if fld else "")
        if name not in values.values:
            known = ", ".join(values.values) or "none: add [pipeline.values]"
            raise PipelineError(f"{where(shown)}, which is not a pipeline value (values: {known})")
        if name not in bound and isinstance(values.values[name], list):
            raise PipelineError(f"{where(shown)}, but the stage is not expanded over {name} "
                                f"(add for_each = \"{name}\")")
        v = bound.get(name, values.values[name])
        if fld is None:
            return v
        if name not in values.fields:
            raise PipelineError(f"{where(shown)}, but [pipeline.values] {name} is not a table of fields")
        table = values.fields[name][v]
        if fld not in table:
            raise PipelineError(f"{where(shown)}, but [pipeline.values.{name}] {v} has no field {fld!r} "
                                f"(fields: {', '.join(table) or 'none'})")
        return table[fld]

    whole = PLACEHOLDER.fullmatch(value)
    if whole:
        return lookup(whole.group(1), whole.group(2))
    return PLACEHOLDER.sub(lambda m: show(lookup(m.group(1), m.group(2))), value)
