"""What the ``fgslam run`` command imports (issue 13, "the whole command counts too"): the k-d tree without the rest
of ``scipy.spatial`` (``fgslam._kdtree``), the multipath revision's modules only for a revision, and the command's
own process without the optional modules of ``fgslam.cli._lean``; the outputs are the same bytes either way."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}

# modules a plain `fgslam run` of a radar log must not import (each cost CPU per command before; none is used)
NOT_IMPORTED = ("scipy.spatial", "scipy.stats", "scipy.special", "scipy.linalg", "scipy.ndimage", "matplotlib",
                "filterpy", "pandas", "dask", "cffi", "charset_normalizer", "frontends.multipath",
                "fgslam.slam.multipath", "fgslam.pipeline")


def _python(code: str, *args: str) -> str:
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, env=ENV, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("scipy_first", [False, True])
def test_kdtree_is_scipys_own_class(scipy_first):
    code = (
        "import sys, json\n"
        + ("import scipy.spatial\n" if scipy_first else "")
        + "from fgslam._kdtree import cKDTree\n"
        "alone = 'scipy.spatial' not in sys.modules\n"
        "import scipy.spatial, scipy.spatial.ckdtree\n"
        "import numpy as np\n"
        "p = np.random.default_rng(0).random((50, 2))\n"
        "d, i = cKDTree(p).query(p[:5] + 0.01, k=3)\n"
        "d2, i2 = scipy.spatial.cKDTree(p).query(p[:5] + 0.01, k=3)\n"
        "print(json.dumps([alone, cKDTree is scipy.spatial.cKDTree, cKDTree.__module__,"
        " bool((i == i2).all() and (d == d2).all())]))\n"
    )
    alone, same, module, equal = json.loads(_python(code))
    assert alone is not scipy_first
    assert same and module == "scipy.spatial._ckdtree" and equal


def test_revision_frontends_are_the_enums():
    from fgslam.cli.run_radar import REVISION_FRONTENDS
    from fgslam.slam.multipath import Frontend

    assert REVISION_FRONTENDS == {f.value for f in Frontend} - {Frontend.CSM.value}


# the command as its own process (argv from sys.argv: fgslam.cli._lean applies), then the modules it holds
_OWN = ("import sys, json, gc\nsys.argv = ['fgslam', 'run', sys.argv[1], '--out', sys.argv[2], '--quiet']\n"
        "from fgslam.cli import main\nrc = main()\n"
        "print(json.dumps([rc, sorted(k for k, v in sys.modules.items() if v is not None), gc.get_freeze_count(),"
        " gc.get_threshold()[0]]))\n")
# the same run called as a library function (fgslam.cli._lean does not apply)
_CALLED = ("import sys, json, gc\nfrom fgslam.cli import main\nthreshold = gc.get_threshold()\n"
           "rc = main(['run', sys.argv[1], '--out', sys.argv[2], '--quiet'])\n"
           "print(json.dumps([rc, 'cffi' in sys.modules and sys.modules['cffi'] is not None, gc.get_freeze_count(),"
           " gc.get_threshold() == threshold]))\n")


@pytest.fixture(scope="module")
def short_tunnel(tmp_path_factory) -> Path:
    log = tmp_path_factory.mktemp("cmd") / "t5"
    subprocess.run([sys.executable, "-m", "fgslam", "simulate", "tunnel", "--seed", "7", "--length", "6", str(log)],
                   cwd=REPO, env=ENV, check=True, capture_output=True)
    return log


def test_run_imports_only_what_it_uses_and_writes_the_same_bytes(short_tunnel, tmp_path):
    rc, modules, frozen, threshold = json.loads(_python(_OWN, str(short_tunnel), str(tmp_path / "own")))
    assert rc == 0
    assert sorted(set(NOT_IMPORTED) & set(modules)) == []
    assert "scipy.spatial._ckdtree" in modules and "gtsam" in modules  # the run did build k-d trees and a graph
    assert frozen > 10_000 and threshold == 10_000  # the imports' objects frozen (fgslam.cli._lean.freeze_imports)
    rc, cffi_loaded, frozen, same_threshold = json.loads(_python(_CALLED, str(short_tunnel), str(tmp_path / "called")))
    assert rc == 0
    assert frozen == 0 and same_threshold  # a program calling main([...]) keeps its collector as it was
    files = sorted(p.name for p in (tmp_path / "own").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "called").iterdir())
    for name in files:
        a, b = (tmp_path / "own" / name).read_bytes(), (tmp_path / "called" / name).read_bytes()
        if name == "report.json":  # run times differ
            a, b = (_untimed(json.loads(x)) for x in (a, b))
        assert a == b, name


def _untimed(obj):
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items()
                if k != "timings" and not k.endswith("_s") and not k.endswith("seconds")}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def test_lean_process_leaves_imported_modules_alone():
    code = ("import sys, json, cffi\nfrom fgslam.cli._lean import lean_process\nlean_process('run')\n"
            "import cffi as again\nprint(json.dumps([again is sys.modules['cffi'], sys.modules.get("
            "'charset_normalizer', 0) is None]))\n")
    pytest.importorskip("cffi")
    same, hidden = json.loads(_python(code))
    assert same and hidden
    code = ("import sys\nfrom fgslam.cli._lean import lean_process\nlean_process('simulate')\n"
            "print('cffi' in sys.modules)")
    assert _python(code) == "False"  # another command: nothing hidden


def test_numba_kernels_run_with_linalg_loaded_alone():
    """The two compiled modules numba's registries import, loaded without ``scipy.linalg``'s package: a kernel
    still loads, ``np.linalg`` inside a kernel still finds LAPACK, and ``scipy.linalg`` still imports."""
    code = ("import sys, json\nfrom fgslam.cli._lean import lean_process\nlean_process('run')\n"
            "import numpy as np\nfrom fgslam._numba import numba\n"
            "@numba.njit\ndef sv(a):\n    return np.linalg.svd(a)[1]\n"
            "s = sv(np.diag([3.0, 2.0]))\nalone = 'scipy.linalg' not in sys.modules\n"
            "import scipy.linalg\n"
            "print(json.dumps([alone, s.tolist(), scipy.linalg.svdvals(np.diag([3.0, 2.0])).tolist()]))\n")
    alone, s, s2 = json.loads(_python(code))
    assert alone and np.allclose(s, [3.0, 2.0]) and np.allclose(s2, [3.0, 2.0])
