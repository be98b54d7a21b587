"""Inverse sensor model in fgslam.grid (Elfes / Thrun et al.) for wide range-only beams, numba vs numpy."""

import numpy as np
import pytest

from fgslam.errors import InputError
from fgslam.grid import GridSpec, InverseSensorModel, LogOddsGrid, beam_cells


def _cell(spec, x, y):
    ix, iy, inside = spec.cell_of(np.array([[x, y]]))
    assert inside[0]
    return iy[0], ix[0]


@pytest.mark.parametrize("use_numba", [False, True])
def test_single_ray_frees_then_occupies_then_leaves_unknown(use_numba):
    spec = GridSpec(-1.0, -1.0, 0.1, 60, 20)
    g = LogOddsGrid(spec)
    m = InverseSensorModel(l_occ=0.9, l_free=-0.4, thickness=0.2)
    f, inc = beam_cells(spec, np.array([[0.0, 0.05]]), np.array([0.0]), np.array([3.0]), 0.0, m, use_numba=use_numba)
    g.update_cells(f, inc)
    assert g.logodds[_cell(spec, 1.55, 0.05)] == pytest.approx(-0.4)
    assert g.logodds[_cell(spec, 3.05, 0.05)] == pytest.approx(0.9)
    assert g.logodds[_cell(spec, 4.05, 0.05)] == 0.0 and not g.observed[_cell(spec, 4.05, 0.05)]
    assert g.logodds[_cell(spec, 1.55, 0.55)] == 0.0  # outside the (zero-width) beam


@pytest.mark.parametrize("use_numba", [False, True])
def test_wide_beam_marks_an_arc_and_spreads_the_occupied_evidence(use_numba):
    spec = GridSpec(-5.0, -5.0, 0.1, 100, 100)
    m = InverseSensorModel(l_occ=1.0, l_free=-0.2, thickness=0.2, spread_occupied=True)
    g = LogOddsGrid(spec, l_min=-10, l_max=10)
    g.update_beams(np.zeros((1, 2)), np.array([0.0]), np.array([3.0]), np.radians(20.0), m)
    c = spec.centers_xy()
    r, a = np.hypot(c[..., 0], c[..., 1]), np.arctan2(c[..., 1], c[..., 0])
    pos = g.logodds > 0
    assert pos.sum() > 10  # the whole arc ...
    assert g.logodds[pos].sum() == pytest.approx(1.0)  # ... shares one unit of evidence
    slack = 0.5 * np.sqrt(2) * spec.resolution  # a touched cell's centre lies within half a diagonal of the sector
    assert np.all(np.abs(r[pos] - 3.0) < 0.1 + slack) and np.all(np.abs(a[pos]) < np.radians(20) + slack / r[pos])
    free = g.logodds < 0
    assert np.all(r[free] < 2.9 + slack) and np.all(np.abs(a[free]) < np.radians(20) + slack / r[free])
    assert g.observed[_cell(spec, 2.0, 2.0 * np.tan(np.radians(15)))]


def test_numba_and_numpy_kernels_agree_on_random_beams():
    pytest.importorskip("numba")
    rng = np.random.default_rng(0)
    spec = GridSpec(-6.0, -6.0, 0.1, 120, 120)
    n = 200
    args = (rng.normal(size=(n, 2)), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 9.0, n), rng.uniform(0, 0.3, n))
    for spread in (False, True):
        m = InverseSensorModel(max_range=7.0, spread_occupied=spread)
        grids = []
        for nb in (False, True):
            g = LogOddsGrid(spec, l_min=-50, l_max=50)
            g.update_cells(*beam_cells(spec, *args, m, use_numba=nb))
            grids.append(g.logodds)
        assert np.allclose(grids[0], grids[1])


def test_repeated_hits_accumulate_and_clamp():
    spec = GridSpec(0.0, 0.0, 0.1, 50, 10)
    g = LogOddsGrid(spec, l_min=-2.0, l_max=2.0)
    m = InverseSensorModel(l_occ=0.85, l_free=-0.4)
    for _ in range(5):
        g.update_beams(np.array([[0.05, 0.55]]), np.array([0.0]), np.array([3.0]), 0.0, m)
    assert g.logodds[_cell(spec, 3.05, 0.55)] == 2.0
    assert g.logodds[_cell(spec, 1.05, 0.55)] == -2.0
    assert g.probability()[_cell(spec, 3.05, 0.55)] > 0.85


def test_bad_inverse_model_and_beams():
    with pytest.raises(InputError):
        InverseSensorModel(l_occ=-1.0)
    spec = GridSpec(0.0, 0.0, 0.1, 10, 10)
    with pytest.raises(InputError, match="beams"):
        beam_cells(spec, np.zeros((2, 2)), np.zeros(3), np.ones(3), 0.0, InverseSensorModel())


def test_numba_beam_kernel_is_loaded_from_the_disk_cache_in_a_second_process(tmp_path):
    """The compiled kernel is cached on disk: a second fresh process with the same cache folder loads it (a cache hit,
    no miss) instead of compiling it again (it did not while the cell lookup was a nested jitted closure)."""
    pytest.importorskip("numba")
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = ("import json, numpy as np\nfrom fgslam.grid import GridSpec, InverseSensorModel, beam_cells, _numba_beam_kernel\n"
            "beam_cells(GridSpec(0, 0, 0.1, 20, 20), np.ones((1, 2)), np.zeros(1), np.ones(1), np.full(1, 0.1),"
            " InverseSensorModel(), use_numba=True)\n"
            "s = _numba_beam_kernel().stats\nprint(json.dumps([sum(s.cache_hits.values()), sum(s.cache_misses.values())]))\n")
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo), NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    runs = [json.loads(subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, check=True,
                                      capture_output=True, text=True).stdout) for _ in range(2)]
    assert runs[0] == [0, 1]  # first process: compiled and written to the empty cache folder
    assert runs[1] == [1, 0]  # second process: loaded from it
