"""Reading user files without surprises: UTF-8 text, YAML without aliases, CSV with bounded fields, typed fields.

Every failure is an ``InputError`` (or the ``error`` class a caller passes, e.g. ``ConfigError``) naming the file,
the line and the field, in one line.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from pathlib import Path
from typing import Any

import yaml

from fgslam.errors import FgslamWarning, InputError

__all__ = [
    "NoAliasSafeLoader",
    "read_text",
    "load_yaml_file",
    "csv_rows",
    "get_number",
    "get_bool",
    "get_numbers",
    "warn",
    "as_finite",
]

# bytes of a text file we read in one go (meta.yaml, configs, sweep files); logs' CSVs are exempt
YAML_MAX_BYTES = 16 * 1024 * 1024


class NoAliasSafeLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses aliases (``*name``): with them a few lines expand into billions of nodes
    ("billion laughs") once anything walks the data. Anchors alone are harmless and accepted."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, f"YAML aliases (*{event.anchor}) are not allowed in fgslam files", event.start_mark
            )
        return super().compose_node(parent, index)


def read_text(path: str | Path, error: type[Exception] = InputError, max_bytes: int | None = None) -> str:
    """The UTF-8 text of ``path``; non-UTF-8 bytes, a directory or a missing file are one-line errors."""
    path = Path(path)
    if path.is_dir():
        raise _err(error, "is a directory, expected a file", path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise _err(error, "file not found", path) from None
    except OSError as exc:
        raise _err(error, f"cannot read: {exc.strerror or exc}", path) from None
    if max_bytes is not None and len(data) > max_bytes:
        raise _err(error, f"file is {len(data)} bytes, more than the {max_bytes} allowed for this kind of file", path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise _err(error, f"column {col}: byte 0x{data[exc.start]:02x} is not UTF-8 text", path, line) from None


def load_yaml_file(path: str | Path, error: type[Exception] = InputError) -> Any:
    """Parse a YAML file with :class:`NoAliasSafeLoader` (no aliases, no Python tags)."""
    text = read_text(path, error, max_bytes=YAML_MAX_BYTES)
    try:
        return yaml.load(text, Loader=NoAliasSafeLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise _err(error, f"invalid YAML: {problem}", path, line) from None
    except RecursionError:
        raise _err(error, "invalid YAML: nested too deeply", path) from None


def csv_rows(path: str | Path, error: type[Exception] = InputError) -> list[list[str]]:
    """All rows of a UTF-8 CSV file (the header included); a malformed row names its line."""
    text = read_text(path, error)
    reader = csv.reader(io.StringIO(text, newline=""))
    rows = []
    try:
        for row in reader:
            rows.append(row)
    except csv.Error as exc:
        raise _err(error, f"malformed CSV: {exc}", path, reader.line_num) from None
    return rows


def as_finite(value: Any) -> float | None:
    """``value`` as a finite float, or None for anything else (bools, text, NaN, inf, ints beyond float range)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        x = float(value)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def get_number(data: dict, key: str, where: str, source: object, *, default: Any = None, integer: bool = False,
               positive: bool = False, nonnegative: bool = False, finite: bool = True) -> Any:
    """``data[key]`` as a float (an int with ``integer``) after checking its type and range; ``default`` when absent
    (``None`` default and absent: the key is required)."""
    if key not in data or data[key] is None:
        if default is None:
            raise InputError(f"field '{where}.{key}' is missing", path=source)
        return default
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"field '{where}.{key}' must be a number, got {value!r}", path=source)
    if integer and not (isinstance(value, int) or (math.isfinite(value) and float(value).is_integer())):
        raise InputError(f"field '{where}.{key}' must be an integer, got {value!r}", path=source)
    if as_finite(value) is None and (finite or isinstance(value, int)):
        raise InputError(f"field '{where}.{key}' must be finite, got {str(value)[:40]!r}", path=source)
    x = int(value) if integer else float(value)
    if finite and not math.isfinite(float(x)):
        raise InputError(f"field '{where}.{key}' must be finite, got {value!r}", path=source)
    if positive and not x > 0:
        raise InputError(f"field '{where}.{key}' must be > 0, got {value!r}", path=source)
    if nonnegative and not x >= 0:
        raise InputError(f"field '{where}.{key}' must be >= 0, got {value!r}", path=source)
    return x


def get_bool(data: dict, key: str, where: str, source: object, default: bool) -> bool:
    """``data[key]`` as a strict boolean (YAML ``true``/``false``; the string ``'false'`` is refused)."""
    value = data.get(key, default)
    if not isinstance(value, bool):
        raise InputError(f"field '{where}.{key}' must be true or false, got {value!r}", path=source)
    return value


def get_numbers(value: Any, where: str, source: object, length: int | None = None) -> list[float]:
    """``value`` as a list of finite numbers (of ``length`` when given)."""
    if not isinstance(value, (list, tuple)):
        raise InputError(f"field '{where}' must be a list of numbers, got {value!r}", path=source)
    if length is not None and len(value) != length:
        raise InputError(f"field '{where}' must hold {length} numbers, got {len(value)}", path=source)
    out = []
    for v in value:
        if as_finite(v) is None:
            raise InputError(f"field '{where}' must hold finite numbers, got {str(v)[:40]!r}", path=source)
        out.append(float(v))
    return out


def check_counts(meta: dict, read: dict[str, int], meta_path: Path, data_path: Path, what: str) -> None:
    """meta.yaml's ``counts`` block (written last by every log writer) against the counts ``read`` from the data
    files (``{"scans": n, ...}``): a mismatch (a cut data file or meta.yaml) is an :class:`InputError` naming
    ``data_path``; a log without the block (older writers) is accepted with a warning that ``what`` cannot be
    detected."""
    counts = meta.get("counts")
    if counts is None:
        warn(f"{meta_path}: no 'counts' block (a log written by an older fgslam, or a meta.yaml cut short); "
             f"{what} cannot be detected")
        return
    if not isinstance(counts, dict) or set(counts) != set(read):
        raise InputError(f"field 'counts' must be a mapping {{{', '.join(read)}}}, got {counts!r}", path=meta_path)
    for key, n_read in read.items():
        n = get_number(counts, key, "counts", meta_path, integer=True, nonnegative=True)
        if n != n_read:
            raise InputError(f"the log holds {n_read} {key} but meta.yaml counts {n} (file truncated or edited?)",
                             path=data_path)


def warn(message: str) -> None:
    """A warning about accepted but doubtful input (the CLI prints it as one ``warning:`` line)."""
    warnings.warn(message, FgslamWarning, stacklevel=3)


def _err(error: type[Exception], message: str, path: object, line: int | None = None) -> Exception:
    if issubclass(error, InputError):
        return error(message, path=path, line=line)
    where = f"{path}:{line}" if line is not None else f"{path}"
    return error(f"{where}: {message}")
