"""How two configs differ, key by key (a resumed run's config against the one a command gives)."""

from __future__ import annotations

from typing import Any

from conquer.config.experiment import Config


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists become tuples (comparable, hashable)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = tuple(v) if isinstance(v, list) else v
    return out


def dict_changes(old: dict, new: dict) -> dict[str, tuple[Any, Any]]:
    """``key -> (old value, new value)`` for every flattened key whose value differs (None: absent)."""
    a, b = flatten(old), flatten(new)
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def config_changes(old: Config, new: Config) -> dict[str, tuple[Any, Any]]:
    """``key -> (old value, new value)`` for every resolved value that differs."""
    return dict_changes(old.to_dict(), new.to_dict())


def describe_changes(changes: dict[str, tuple[Any, Any]], most: int = 8) -> str:
    """``model.x: 1 -> 2, train.y: a -> b`` (the first ``most``, then how many more)."""
    shown = [f"{k}: {a!r} -> {b!r}" for k, (a, b) in list(changes.items())[:most]]
    more = len(changes) - most
    return ", ".join(shown) + (f" (+{more} more)" if more > 0 else "")
