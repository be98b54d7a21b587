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


def from_dict(cls: type[T], data: dict | None, where: str = "config", base: T | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclasses and enums are converted, unknown keys raise.

    A partial mapping overrides only the keys it names: the others keep ``base``'s values (``cls()`` when no base
    is given), and a nested mapping is merged the same way onto the parent's value of that field, so a component's
    own defaults survive (e.g. ``slam: {backend: {relinearize_threshold: 0.05}}`` keeps the laser backend's QR)."""
    if base is None:
        base = cls()
    if data is None:
        return base
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        current = getattr(base, name)
        if isinstance(value, dict) and dataclasses.is_dataclass(current) and not isinstance(current, type):
            kwargs[name] = from_dict(type(current), value, f"{where}.{name}", base=current)
        else:
            kwargs[name] = _convert(hints.get(name), value, f"{where}.{name}")
    try:
        return dataclasses.replace(base, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _convert(tp: Any, value: Any, where: str) -> Any:
    """``value`` checked against the type hint ``tp`` (strict: ``'false'`` is not a bool, ``[0.1]`` is not a
    3-tuple); unknown or unhinted types pass through unchanged."""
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
        except (ValueError, TypeError):
            raise ConfigError(f"{where}: {value!r} is not one of {[e.value for e in tp]}") from None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            raise ConfigError(f"{where}: {str(value)[:40]}... is too large") from None
    if tp is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if tp in (float, int) and not isinstance(value, (int, float)) or (tp in (float, int) and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str and not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
            return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        return tuple(value)
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        return [_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)] if args else list(value)
    if origin is dict and not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping, got {value!r}")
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
    """A YAML configuration file as a dict (empty file: ``{}``); UTF-8, no aliases, a mapping at the top.
    Every problem is a one-line ``ConfigError`` naming the file (and line)."""
    from fgslam.io.safe import load_yaml_file

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found" if not path.is_dir() else f"{path}: is a directory, expected a file")
    data = load_yaml_file(path, ConfigError)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of settings at the top, got {type(data).__name__}")
    return data


def save_yaml(path: str | Path, obj: Any) -> Path:
    path = Path(path)
    path.write_text(yaml.safe_dump(to_dict(obj), sort_keys=False), encoding="utf-8")
    return path
