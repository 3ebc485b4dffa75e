"""The generic builder of bowdend.config: a mapping read from YAML → a frozen dataclass.

Field types (bool, int, float, str, tuples, dicts, nested dataclasses, optional) are
enforced, and the ``lo``/``hi``/``lo_open``/``choices`` metadata of each field; every
error is a ConfigError naming the file and the dotted key. Kept apart from the config
tree itself so either can be read without the other.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from typing import Any, get_args, get_origin

from bowdend.errors import ConfigError

INT_RANGE = (-(2**63), 2**63 - 1)    # any int key: beyond it no device, count or OS call makes sense


def short(value: Any, limit: int = 60) -> str:
    """repr of an operator's value, cut: an error message never carries a whole document."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _convert(tp: Any, value: Any, file: str, key: str) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if str in inner and isinstance(value, str):     # a word among numbers ("auto")
            return value
        return _convert(next((a for a in inner if a is not str), inner[0]), value, file, key)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a mapping, got {type(value).__name__}")
        return build(tp, value, file, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(file, key, "expected a list")
        return tuple(_convert(get_args(tp)[0], v, file, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a mapping, got {type(value).__name__}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {short(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, f"expected an integer, got {short(value)}")
        if not INT_RANGE[0] <= value <= INT_RANGE[1]:
            raise ConfigError(file, key, f"{short(value)} is out of range")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, key, f"expected a number, got {short(value)}")
        if isinstance(value, int) and not INT_RANGE[0] <= value <= INT_RANGE[1]:
            raise ConfigError(file, key, f"{short(value)} is out of range")
        if not math.isfinite(value):
            raise ConfigError(file, key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {short(value)}")
        return value
    raise TypeError(f"config type {tp} not supported")  # a bug in this module, not in the file


def _range(meta: dict[str, Any], value: Any, file: str, key: str) -> None:
    if value is None:
        return
    choices = meta.get("choices")
    if choices is not None and (isinstance(value, str) or meta.get("lo") is None) and value not in choices:
        raise ConfigError(file, key, f"{short(value)} is not one of {', '.join(map(str, choices))}")
    if isinstance(value, str):
        return
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        raise ConfigError(file, key, f"{value} must be {'>' if meta.get('lo_open') else '>='} {lo}")
    if hi is not None and value > hi:
        raise ConfigError(file, key, f"{value} must be <= {hi}")


def build(cls: type, mapping: dict, file: str, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)
              if not f.metadata.get("internal") and not f.metadata.get("extra")}
    extra_field = next((f.name for f in dataclasses.fields(cls) if f.metadata.get("extra")), None)
    values: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    for key, value in mapping.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if key not in fields and extra_field is not None:
            extra[key] = value      # the protocol's key: checked once the protocol is known
            continue
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(fields)})"
            raise ConfigError(file, dotted, f"unknown key{hint}")
        f = fields[key]
        converted = _convert(hints[key], value, file, dotted)
        _range(f.metadata, converted, file, dotted)
        values[key] = converted
    if extra_field is not None:
        values[extra_field] = extra
    return cls(**values)
