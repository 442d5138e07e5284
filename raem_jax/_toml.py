"""Configuration as frozen dataclasses, loaded strictly from TOML.

Any frozen dataclass is a config: :func:`load_config` builds it (nested dataclasses from TOML
tables) and rejects unknown keys, missing required keys and values of the wrong type with a
``ValueError`` that names the key; :func:`dump_config` writes the resolved config back as TOML,
so a run directory records exactly what ran. Each stage keeps its own config dataclass beside its
code (e.g. :class:`raem_jax.policies.PolicyConfig`); an experiment config nests them.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["ConfigError", "dump_config", "load_config", "read_toml"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config that cannot be loaded: unknown key, missing key, wrong type or bad value."""


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp, where: str):
    """``value`` (from TOML) as type ``tp``, or a ConfigError naming ``where``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: {value!r} matches none of {' | '.join(_type_name(a) for a in args)}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        items = [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table for {tp.__name__}, got {type(value).__name__}")
        return _build(tp, value, where)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config type {_type_name(tp)}")


def _build(cls: type[T], table: Mapping, where: str) -> T:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.metadata.get("toml", True)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where or cls.__name__}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
            f"expected one of {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name in table:
            kwargs[name] = _convert(table[name], hints[name], key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key}: required key is missing")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        msg = str(e)
        own = f"{cls.__name__}: "
        if msg.startswith(own):  # the dataclass named itself: one prefix, not two
            msg = msg[len(own):]
        raise ConfigError(f"{where or cls.__name__}: {msg}") from None


def _looks_like_path(source) -> bool:
    """A one-line string that is not TOML text (no ``=``, no table header) names a file."""
    return isinstance(source, str) and "\n" not in source and "=" not in source and not source.lstrip().startswith("[")


def read_toml(source: str | os.PathLike | Mapping | None) -> Mapping:
    """The TOML document of a file (a path, or a string ending in ``.toml``), a TOML string or a mapping.

    ``None`` gives an empty document; errors (missing file, invalid TOML) are a ConfigError.
    """
    if source is None:
        return {}
    if isinstance(source, Mapping):
        return source
    if isinstance(source, os.PathLike) or _looks_like_path(source):
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        text, origin = path.read_text(), str(path)
    else:
        text, origin = str(source), "<string>"
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{origin}: not valid TOML: {e}") from e


def load_config(cls: type[T], source: str | os.PathLike | Mapping | None = None, *, section: str | None = None) -> T:
    """Build the frozen dataclass ``cls`` from a TOML file, a TOML string or a mapping, strictly.

    ``None`` gives the defaults. ``section`` picks one table of the document (e.g. ``"risk"``, or
    ``"policy.raem_fisherrf"`` for a nested one). A field with ``metadata={"toml": False}`` is not
    a config key: TOML cannot set it and :func:`dump_config` leaves it out.
    A string is TOML text when it holds a newline, an ``=`` or a table header, and a file name
    otherwise (any suffix; the file is read as TOML).
    """
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"load_config: {cls!r} is not a dataclass type")
    table = read_toml(source)
    if section is not None:
        for part in section.split("."):
            if not isinstance(table, Mapping) or part not in table:
                raise ConfigError(f"config has no [{section}] table")
            table = table[part]
    return _build(cls, table, section or "")


def toml_value(v) -> str:
    """``v`` (bool, number, string or list of them) as TOML value text, as ``load_config`` reads it back."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {type(v).__name__} {v!r} as a TOML value")


def dump_config(config, *, section: str | None = None) -> str:
    """TOML text of a config dataclass (nested dataclasses become tables); ``load_config`` reads it back."""
    lines: list[str] = []
    tables: list[tuple[str, Any]] = []
    for f in dataclasses.fields(config):
        if not f.metadata.get("toml", True):
            continue
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            tables.append((f.name, v))
        elif v is not None:
            lines.append(f"{f.name} = {toml_value(v)}")
    out = []
    if section:
        out.append(f"[{section}]")
    out += lines
    for name, sub in tables:
        out.append("")
        out.append(dump_config(sub, section=f"{section}.{name}" if section else name).rstrip())
    return "\n".join(out) + "\n"
