"""TOML configuration for every frozen config dataclass: one loader that rejects unknown keys.

``load_config(path, cls)`` reads a TOML file into ``cls`` (e.g. :class:`tools.replay.ReplayConfig`); tables map
to nested dataclasses, arrays of tables to tuples of dataclasses (``[[estimator.vibration.modes]]``). Missing
keys keep their documented defaults; an unknown key or a value of the wrong type is a one-line
``ValueError`` naming the file and the dotted key. ``to_dict``/``to_toml`` give the resolved configuration
(written into every output log as MCAP metadata so a run can be reproduced).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str, src: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, src)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if errors else f"{src}: {key}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{src}: {key}: expected a table, got {type(value).__name__}")
        return from_dict(tp, value, src=src, prefix=key + ".")  # type: ignore[arg-type]
    if origin is tuple:
        if not isinstance(value, list):
            raise ValueError(f"{src}: {key}: expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]", src) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{src}: {key}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]", src) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{src}: {key}: expected true/false, got {_toml_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{src}: {key}: expected an integer, got {_toml_repr(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{src}: {key}: expected a number, got {_toml_repr(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{src}: {key}: expected a string, got {_toml_repr(value)}")
        return value
    return value


def _toml_repr(value: object) -> str:
    """A value as the TOML file spells it (``true``, ``"text"``, ``[1, 2]``), for error messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_repr(v) for v in value) + "]"
    if isinstance(value, dict):
        return "a table"
    return repr(value)


def from_dict(cls: type[T], data: dict[str, Any], *, src: str = "<config>", prefix: str = "") -> T:
    """Build ``cls`` from a (TOML-like) dict; unknown keys raise ``ValueError``."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in names:
            raise ValueError(f"{src}: unknown key {prefix}{key!s} (known: {', '.join(names)})")
        kwargs[key] = _coerce(value, hints[key], prefix + key, src)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{src}: {prefix.rstrip('.') or cls.__name__}: {e}") from e


def load_config(path: str | os.PathLike[str], cls: type[T]) -> T:
    """Read a TOML file into ``cls`` (defaults for missing keys, ``ValueError`` for unknown ones)."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"{p}: no such configuration file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{p}: not valid TOML: not UTF-8 text (byte {e.start})") from None
    except IsADirectoryError:
        raise ValueError(f"{p}: is a folder, not a configuration file") from None
    return from_dict(cls, data, src=p)


def loads_config(text: str, cls: type[T], *, src: str = "<string>") -> T:
    """Like :func:`load_config` from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{src}: not valid TOML: {e}") from None
    return from_dict(cls, data, src=src)


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain dict (tuples become lists), the inverse of :func:`from_dict`."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        raise ValueError("TOML has no null")
    return _toml_value(str(v))


def to_toml(obj: Any) -> str:
    """Resolved configuration as TOML text (round-trips through :func:`loads_config`)."""
    lines: list[str] = []

    def emit(d: dict[str, Any], path: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and not _is_table_list(v) and v is not None}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        arrays = {k: v for k, v in d.items() if _is_table_list(v)}
        if path and (scalars or not (tables or arrays)):
            lines.append(f"[{path}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        if scalars:
            lines.append("")
        for k, v in arrays.items():
            for item in v:
                lines.append(f"[[{path + '.' if path else ''}{k}]]")
                for kk, vv in item.items():
                    lines.append(f"{kk} = {_toml_value(vv)}")
                lines.append("")
        for k, v in tables.items():
            emit(v, f"{path}.{k}" if path else k)

    emit(to_dict(obj), "")
    return "\n".join(lines).rstrip() + "\n"


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, dict) for x in v)
