"""Output directories of a run: written into a temporary sibling folder and moved into place at the end.

A run writes everything into ``.<name>.incomplete-<pid>`` next to the requested folder (which also holds an
``INCOMPLETE`` marker file) and renames it to ``<name>`` only when every file is written. A killed run therefore
leaves either the previous complete results or a folder that says it is incomplete; ``fgslam eval`` refuses the
latter. With ``force`` the earlier folder is replaced as a whole, so no stale file of an earlier run survives;
nothing is ever written through a symlink.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from fgslam.config import to_dict
from fgslam.errors import InputError, OutputExistsError

__all__ = ["output_dir", "prepare_output_dir", "write_json", "check_complete", "INCOMPLETE_MARKER"]

INCOMPLETE_MARKER = "INCOMPLETE"
_INCOMPLETE_TAG = ".incomplete-"
# files whose presence marks a folder as fgslam output (a run, a demo, a sweep, a log): the only folders --force replaces
_OUTPUT_MARKERS = ("report.json", "config.yaml", "summary.json", "sweep.json", "meta.yaml", INCOMPLETE_MARKER)
# temporary folders handed out by output_dir() and not yet committed: prepare_output_dir() inside them is a no-op
_ACTIVE: set[Path] = set()


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_output_path(path: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """``path`` as an absolute path after refusing a symlink, a non-directory, and any overlap with ``inputs``
    (output equal to, inside, or containing an input)."""
    path = Path(path)
    if path.is_symlink():
        raise OutputExistsError(f"{path}: is a symlink; give the real directory (outputs never follow symlinks)")
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: exists and is not a directory")
    real = Path(os.path.realpath(path))
    for item in inputs:
        if item is None:
            continue
        inp = Path(os.path.realpath(item))
        if _inside(real, inp) or _inside(inp, real):
            raise OutputExistsError(f"{path}: output folder overlaps the input {item} (equal, inside or containing it)")
    cwd = Path(os.path.realpath(os.getcwd()))
    if _inside(cwd, real):
        raise OutputExistsError(f"{path}: output folder is the working directory or one of its parents")
    return real


def _check_replaceable(path: Path, force: bool) -> None:
    if not path.is_dir():
        return
    names = [p.name for p in path.iterdir()]
    if not names:
        return
    if not force:
        raise OutputExistsError(f"{path}: directory already holds results; use --force to overwrite")
    if not any(m in names for m in _OUTPUT_MARKERS):
        raise OutputExistsError(
            f"{path}: holds files that are not fgslam outputs (e.g. {sorted(names)[0]!r}); --force replaces only "
            "fgslam output folders, so remove them yourself or choose another --out"
        )


@contextlib.contextmanager
def output_dir(path: str | Path, force: bool = False, inputs: Iterable[str | Path] = ()) -> Iterator[Path]:
    """Context manager: a fresh temporary folder to write the outputs of ``path`` into.

    Refused up front (``OutputExistsError``) when ``path`` holds results and ``force`` is not given, when it is a
    symlink or a file, or when it overlaps any of ``inputs``. On normal exit the temporary folder replaces ``path``
    (the previous folder, if any, is removed only after the new one is in place); on an exception it is removed.
    A process killed inside the block leaves ``.<name>.incomplete-<pid>`` with an ``INCOMPLETE`` file in it.
    """
    final = check_output_path(path, inputs)
    _check_replaceable(final, force)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}{_INCOMPLETE_TAG}{os.getpid()}"
    if tmp.exists() or tmp.is_symlink():
        _remove(tmp)
    tmp.mkdir()
    (tmp / INCOMPLETE_MARKER).write_text(
        f"this folder is the unfinished output of a run into {final}; it is renamed there when the run completes\n",
        encoding="utf-8",
    )
    _ACTIVE.add(tmp)
    try:
        yield tmp
    except BaseException:
        _ACTIVE.discard(tmp)
        _remove(tmp)
        raise
    _ACTIVE.discard(tmp)
    (tmp / INCOMPLETE_MARKER).unlink()
    old = None
    if final.exists():
        _check_replaceable(final, force)  # re-checked: another process may have written there meanwhile
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        if old.exists():
            _remove(old)
        final.rename(old)
    tmp.rename(final)
    if old is not None:
        _remove(old)


def _remove(path: Path) -> None:
    if path.is_symlink() or not path.is_dir():
        path.unlink()
    else:
        shutil.rmtree(path)  # removes links inside, never their targets


def prepare_output_dir(path: str | Path, force: bool = False) -> Path:
    """Create ``path`` (parents too). If it already holds files, refuse unless ``force``.

    Inside a temporary folder of :func:`output_dir` (the usual case: writers receive that folder) this only creates
    the folder. Outside one, ``force`` keeps the old files and overwrites them one by one; prefer :func:`output_dir`.
    """
    path = Path(path)
    real = Path(os.path.realpath(path))
    if any(_inside(real, t) for t in _ACTIVE):
        real.mkdir(parents=True, exist_ok=True)
        return path
    if path.is_symlink():
        raise OutputExistsError(f"{path}: is a symlink; give the real directory (outputs never follow symlinks)")
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path}: exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise OutputExistsError(f"{path}: directory already holds results; use --force to overwrite")
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_complete(folder: str | Path) -> None:
    """Refuse (``InputError``) a results folder a run did not finish: its temporary folder (``INCOMPLETE`` marker or
    ``.incomplete-`` name), or a run folder (``config.yaml`` or ``trajectory.tum`` inside) without ``report.json``."""
    folder = Path(folder)
    if (folder / INCOMPLETE_MARKER).exists() or _INCOMPLETE_TAG in folder.name:
        raise InputError("results folder of an unfinished run (INCOMPLETE marker); re-run it", path=folder)
    if (folder / "config.yaml").is_file() and (folder / "trajectory.tum").is_file() and not (folder / "report.json").is_file():
        raise InputError("results folder has no report.json: the run did not finish; re-run it", path=folder)


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` (JSON has no NaN/Infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as strict JSON: NaN and infinities become ``null`` (they have no JSON spelling)."""
    path = Path(path)
    text = json.dumps(_finite(to_dict(data)), indent=2, sort_keys=False, allow_nan=False)
    path.write_text(text + "\n", encoding="utf-8")
    return path
