"""Typed configuration helpers: dataclass <-> plain dict/YAML, with unknown keys rejected by name."""

from __future__ import annotations

import dataclasses
import enum
import typing
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml

from fgslam.errors import ConfigError, InputError

__all__ = ["to_dict", "from_dict", "load_yaml", "save_yaml", "check_mapping"]

T = TypeVar("T")


def to_dict(obj: Any) -> Any:
    """Plain, YAML/JSON-safe representation of a (nested) config dataclass."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def from_dict(cls: type[T], data: dict | None, where: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclasses and enums are converted, unknown keys raise."""
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints.get(name), value, f"{where}.{name}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        tp = args[0] if len(args) == 1 else tp
        origin = typing.get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{where}: {value!r} is not one of {[e.value for e in tp]}") from None
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if tp in (float, int) and not isinstance(value, (int, float)) or (tp in (float, int) and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value


def check_mapping(data: object, allowed: set[str], section: str, source: object) -> dict:
    """``data`` as a dict after checking it is a mapping with no keys outside ``allowed`` (file sections such as a
    meta.yaml block); ``InputError`` naming ``source`` and ``section`` otherwise."""
    if not isinstance(data, dict):
        raise InputError(f"{section} must be a mapping, got {type(data).__name__}", path=source)
    unknown = set(data) - set(allowed)
    if unknown:
        raise InputError(f"unknown {section} keys {sorted(unknown)} (allowed: {sorted(allowed)})", path=source)
    return data


def load_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {str(exc).splitlines()[0]}") from None
    return data or {}


def save_yaml(path: str | Path, obj: Any) -> Path:
    path = Path(path)
    path.write_text(yaml.safe_dump(to_dict(obj), sort_keys=False), encoding="utf-8")
    return path
