"""What every config section checks when it is built (its ``__post_init__``), however it is
built: from a TOML file, in code, or by :func:`dataclasses.replace`."""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Literal

from conquer.errors import ConfigError


@functools.cache
def _literal_fields(cls: type) -> tuple[tuple[str, tuple[Any, ...], bool], ...]:
    """``(name, choices, is_tuple)`` of the fields typed ``Literal[...]`` or ``tuple[Literal[...], ...]``."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if typing.get_origin(tp) is Literal:
            out.append((f.name, typing.get_args(tp), False))
        elif typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            if len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is Literal:
                out.append((f.name, typing.get_args(args[0]), True))
    return tuple(out)


def check_choices(obj: Any, section: str) -> None:
    """Every ``Literal`` field of the dataclass ``obj`` holds one of its choices (a
    :class:`~conquer.errors.ConfigError` naming ``section.field`` otherwise)."""
    for name, choices, many in _literal_fields(type(obj)):
        value = getattr(obj, name)
        for v in value if many else (value,):
            if v not in choices:
                raise ConfigError(f"{section}.{name}: must be one of {', '.join(map(repr, choices))}, got {v!r}")


def check_non_negative(obj: Any, section: str, names: tuple[str, ...]) -> None:
    """Each named field of ``obj`` is >= 0 (else a ConfigError naming ``section.field``)."""
    for name in names:
        if getattr(obj, name) < 0:
            raise ConfigError(f"{section}.{name}: must be >= 0, got {getattr(obj, name)}")
