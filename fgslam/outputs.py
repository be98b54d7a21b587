"""Output directories of a run: never overwrite earlier results unless ``force`` is given."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fgslam.config import to_dict
from fgslam.errors import OutputExistsError

__all__ = ["prepare_output_dir", "write_json"]


def prepare_output_dir(path: str | Path, force: bool = False) -> Path:
    """Create ``path`` (parents too). If it already holds files, refuse unless ``force``.

    With ``force`` the files are left in place and overwritten one by one as the run writes them.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise OutputExistsError(f"{path}: directory already holds results; use --force to overwrite")
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: str | Path, data: Any) -> Path:
    path = Path(path)
    path.write_text(json.dumps(to_dict(data), indent=2, sort_keys=False) + "\n", encoding="utf-8")
    return path
