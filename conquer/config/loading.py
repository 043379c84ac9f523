"""Configs from TOML files: ``base`` files underneath, ``--set`` overrides on top, every value
type-checked against its field (unknown keys and wrong types name the file and the key);
and the resolved config back to TOML."""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal

from conquer.config.conquer_parts import renamed_key_message
from conquer.config.experiment import Config
from conquer.errors import ConfigError
from conquer.nearest import did_you_mean
from conquer.resources import not_found, resolve_shipped, shipped_file

# tomllib is in the standard library from Python 3.11; tomli is the same parser for 3.10.
if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; convert lists to tuples, ints to floats."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in args:
            if arg is type(None) and value is None:
                return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (list, dict):
        expected = origin
        if not isinstance(value, expected):
            raise ConfigError(f"{where}: expected a {expected.__name__}, got {type(value).__name__}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is bool or tp is str:
        if not isinstance(value, tp):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
        return value
    return value


#: Keys earlier versions wrote (a run's resolved config.toml, a checkpoint's config) that no
#: longer mean anything: dropped on load so that old runs still resume and old checkpoints load.
RETIRED_KEYS = (("prepare", "frames_per_row_group"),)


def _drop_retired(data: dict[str, Any]) -> dict[str, Any]:
    out = dict(data)
    for section, key in RETIRED_KEYS:
        if isinstance(out.get(section), dict) and key in out[section]:
            out[section] = {k: v for k, v in out[section].items() if k != key}
    return out


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        moved = _renamed(f"{prefix}{unknown[0]}", data[unknown[0]])
        if moved:
            raise ConfigError(f"config key {moved}: no silent alias, write the new key")
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]}{did_you_mean(unknown[0], names, prefix)} "
            f"(known keys{' of ' + where if where else ''}: {', '.join(sorted(names))})"
        )
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)  # each section validates itself (__post_init__)


def _renamed(key: str, value: Any) -> str | None:
    """The first former key at or under ``key`` (a table's keys too) and where it lives now."""
    if isinstance(value, dict) and value:
        first = sorted(value)[0]
        return _renamed(f"{key}.{first}", value[first]) or renamed_key_message(key)
    return renamed_key_message(key)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Build and validate a :class:`Config` from a plain dict (as parsed from TOML)."""
    return _build(Config, _drop_retired(data), "")


def _base_file(path: Path, base: str) -> Path:
    """A ``base`` file: relative to the file naming it, else a shipped config of that name
    (so a config of one's own can build on ``base = "voxel_detr_tiny.toml"`` anywhere)."""
    here = path.parent / base
    if here.exists():
        return here.resolve()
    shipped = shipped_file(base, "config")
    if shipped is None:
        raise ConfigError(f"{path}: base: {not_found(here, 'config')}")
    return shipped.resolve()


def _read_toml(path: Path, chain: tuple[Path, ...] = (), visited: list[Path] | None = None) -> dict[str, Any]:
    """A config file as a dict, with its ``base = "other.toml"`` (:func:`_base_file`) merged
    underneath; ``visited`` collects the files read, the file itself first."""
    if visited is not None:
        visited.append(path.resolve())
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.__class__.__name__}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: expected a file name, got {base!r}")
    base_path = _base_file(path, base)
    if base_path in chain or base_path == path.resolve():
        raise ConfigError(f"{path}: base files form a cycle through {base_path.name}")
    return merge_dicts(_read_toml(base_path, chain + (path.resolve(),), visited), data)


def find_config(path: str | Path) -> Path:
    """The config file ``path`` means: the file itself when it exists, else the shipped config
    it names (``voxel_detr_tiny``, ``voxel_detr_tiny.toml`` or ``configs/voxel_detr_tiny.toml``)."""
    return resolve_shipped(path, "config", ConfigError)


def config_files(path: str | Path) -> list[Path]:
    """A config file (or a shipped config's name) and the base files under it (what its
    contents depend on), the file itself first."""
    visited: list[Path] = []
    _read_toml(find_config(path), visited=visited)
    return visited


def merge_dicts(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, tables merged key by key (a value in ``top`` wins)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge_dicts(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Dotted-key overrides (``{"model.query_contrast.tau": 0.5}``) applied to a config dict."""
    out = data
    for key, value in overrides.items():
        parts = key.split(".")
        if not all(parts):
            raise ConfigError(f"bad override key {key!r}")
        nested: Any = value
        for part in reversed(parts):
            nested = {part: nested}
        out = merge_dicts(out, nested)
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``"model.query_contrast.tau=0.5"`` -> ``("model.query_contrast.tau", 0.5)``; the value is read as TOML."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word: a string
    return key.strip(), value


def config_file_keys(path: str | Path) -> set[str]:
    """The top-level keys of a config file (its base files' included), e.g. to tell a whole
    resolved config from a damaged one."""
    return set(_read_toml(find_config(path)))


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> Config:
    """Load a TOML config file or a shipped config by name (:func:`find_config`), its ``base``
    file underneath, ``overrides`` on top, with one clear error for a missing, malformed or
    invalid file."""
    path = find_config(path)
    data = _read_toml(path)
    for key in overrides or {}:
        check_override_key(key)
    try:
        return config_from_dict(apply_overrides(data, overrides or {}))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def check_override_key(key: str) -> None:
    """An override's dotted key (``--set`` / a pipeline's ``set``) names a config value: else
    an error naming the override, the first unknown part and the nearest valid key."""
    moved = renamed_key_message(key)
    if moved:
        raise ConfigError(f"override {key} (--set): {moved}; no silent alias, write the new key")
    cls: Any = Config
    parts = key.split(".")
    for depth, part in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
        where = ".".join(parts[:depth])
        prefix = f"{where}." if where else ""
        if part not in fields:
            hint = did_you_mean(part, fields, prefix) if fields else f" ({where} is a value, not a section)"
            raise ConfigError(f"override {key} (--set): no config key {prefix}{part}{hint}")
        cls = typing.get_type_hints(cls)[part]


def config_to_toml(cfg: Config) -> str:
    """The resolved config (every value, defaults included) as TOML; loads back to ``cfg``."""
    import tomli_w

    def plain(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    header = f"# Resolved config of run {cfg.name!r}: every value, defaults included (written by conquer train).\n"
    return header + tomli_w.dumps(plain(cfg.to_dict()))
