"""Which reader a log needs: one small function, keyed by the ``format`` in meta.yaml or the file content."""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

from fgslam.errors import InputError
from fgslam.io.safe import load_yaml_file

__all__ = ["detect_log_format", "CARMEN"]

CARMEN = "carmen"


def detect_log_format(path: str | Path) -> str:
    """Return the log format of ``path``: the ``format`` string of a log directory's meta.yaml
    (e.g. ``fgslam-radar-log/1``), or ``"carmen"`` for a CARMEN ``.log``/``.log.gz`` text log."""
    path = Path(path)
    if path.is_dir():
        meta = path / "meta.yaml"
        if not meta.is_file():
            raise InputError("log directory has no meta.yaml", path=path)
        data = load_yaml_file(meta)
        if not isinstance(data, dict) or not isinstance(data.get("format"), str):
            raise InputError("meta.yaml has no 'format' string", path=meta)
        return data["format"]
    if path.is_file():
        try:
            with open(path, "rb") as fh:
                gz = fh.read(2) == b"\x1f\x8b"  # gzip by its bytes, whatever the file is called
            opener = gzip.open if gz else open
            with opener(path, "rt", encoding="latin-1") as fh:
                head = [fh.readline(65536) for _ in range(200)]  # bounded: a binary file has no newlines
        except (OSError, EOFError, zlib.error) as exc:
            raise InputError(f"cannot read log: {exc}", path=path) from None
        tags = {line.split(maxsplit=1)[0] for line in head if line.strip() and not line.startswith("#")}
        if tags & {"FLASER", "ODOM", "PARAM", "ROBOTLASER1", "RAWLASER1"}:
            return CARMEN
        raise InputError("unrecognised log file (not a CARMEN log)", path=path)
    raise InputError("log not found", path=path)
