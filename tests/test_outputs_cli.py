"""The CLI's edges (issue 16): --help imports no sub-command's heavy modules, the help lines listed without importing
match each module's own, and an unexpected exception is one line (the traceback only with --debug)."""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import fgslam.cli as cli

REPO = Path(__file__).resolve().parents[1]


def test_cli_help_matches_modules():
    for name, (module, help_text) in cli.COMMANDS.items():
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        importlib.import_module(module).register(sub)
        (action,) = [a for a in sub._choices_actions if a.dest == name]
        assert action.help == help_text, name


def test_help_imports_no_backend():
    code = "import sys; from fgslam.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n" \
           "print(sorted(m for m in ('gtsam', 'scipy', 'numba', 'matplotlib', 'fgslam.pipeline') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}).stdout
    assert out.strip().splitlines()[-1] == "[]"


def _boom(args):
    raise ZeroDivisionError("a bug\nover two lines")


def test_unexpected_error_is_one_line(monkeypatch, capsys):
    import fgslam.cli.eval

    monkeypatch.setattr(fgslam.cli.eval, "_eval", _boom)  # registered as the command's func when the parser is built
    monkeypatch.delenv("FGSLAM_DEBUG", raising=False)
    assert cli.main(["eval", "a", "b"]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert "ZeroDivisionError: a bug over two lines" in err and "--debug" in err
    with pytest.raises(ZeroDivisionError):
        cli.main(["eval", "a", "b", "--debug"])
    monkeypatch.setenv("FGSLAM_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        cli.main(["eval", "a", "b"])


def test_numba_cache_stays_out_of_the_package(tmp_path):
    """Compiled kernels are cached in the user's cache folder, never in ``__pycache__`` beside the (installed)
    sources: those folders outlive ``pip uninstall`` and shadow a later editable install (issue 16)."""
    pkg = tmp_path / "site-packages"
    shutil.copytree(REPO / "fgslam", pkg / "fgslam", ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import numpy as np\nfrom fgslam.grid import GridSpec, InverseSensorModel, beam_cells\n"
            "beam_cells(GridSpec(0, 0, 0.1, 20, 20), np.ones((1, 2)), np.zeros(1), np.ones(1), np.full(1, 0.1),"
            " InverseSensorModel(), use_numba=True)\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(pkg), XDG_CACHE_HOME=str(tmp_path / "cache"))
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, check=True, capture_output=True)
    assert not list(pkg.rglob("*.nbi")) and not list(pkg.rglob("*.nbc"))
    assert list((tmp_path / "cache" / "fgslam" / "numba").rglob("*.nbi"))
