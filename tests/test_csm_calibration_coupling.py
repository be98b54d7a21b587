"""How the free axes follow a degenerate one: from the points' geometry, not from the clipped surface (simulated,
seeded; issue 15, benchmarks/results/csm_calibration.md 2026-12-18 f)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam import se2
from frontends.csm import LookupTable, LookupTableConfig, _geometric_coupling
from frontends.sim.csm_pairs import reference_case


def _corridor_nees(seed: int, n: int, **matcher):
    rng = np.random.default_rng(seed)
    nees, flagged = [], []
    for _ in range(n):
        c = reference_case("corridor", rng)
        r, value = c.match(**matcher)
        nees.append(value)
        flagged.append(bool(r.degenerate[c.degenerate_axis]))
    return np.array(nees), np.array(flagged)


def test_range_cut_corridor_free_axes_are_not_over_confident():
    """Seed 12 of the laser corridor (default settings, 30 matches; the seed whose tail showed the cause while
    diagnosing, so not held out): every match is flagged along the track, and the surface's regression of y / theta
    on x inside the +-0.3 m window (a rippled ridge) carried by the 10 m along-track sigma made the free axes
    over-confident wherever the true along-track error is large: NEES p95 58, mean 12.8 with the surface's slope
    (``geometric_coupling=False``, the matcher before 2026-12-18 f). With the coupling from the geometry: p95 6.0,
    mean 1.86 (2 free dof: 2 is calibrated)."""
    nees, flagged = _corridor_nees(12, 30)
    assert flagged.all()
    assert np.percentile(nees, 95) < 12.0 and nees.mean() < 4.5, (nees.mean(), np.percentile(nees, 95))
    old, old_flagged = _corridor_nees(12, 30, geometric_coupling=False)
    assert old_flagged.all() and np.percentile(old, 95) > 12.0  # the case is the one the old rule failed


def _walls_information(phi: float) -> np.ndarray:
    """Gauss-Newton information (table axes x, y, theta) of points on two long parallel walls 4 m apart, oblique
    at ``phi``: each point constrains only its wall's normal, ``a = [n, n . dR/dtheta p]``."""
    rot = se2.rotation(phi)
    t = np.linspace(-5.0, 5.0, 101)
    pts = np.concatenate([np.stack([t, np.full_like(t, s)], axis=1) for s in (-2.0, 2.0)]) @ rot.T
    n = rot @ np.array([0.0, 1.0])
    a = np.stack([np.full(len(pts), n[0]), np.full(len(pts), n[1]), -pts[:, 1] * n[0] + pts[:, 0] * n[1]], axis=1)
    return a.T @ a + 1e-9 * np.eye(3)


@pytest.mark.parametrize("phi_deg", [0.0, 20.0, -35.0])
def test_geometric_coupling_follows_an_oblique_corridor(phi_deg):
    """x flagged: y follows x along the corridor (dy/dx = tan(phi)) and theta does not move (the two walls are
    symmetric); a straight corridor along x gives no coupling at all."""
    phi = math.radians(phi_deg)
    free, fixed = np.array([False, True, True]), np.array([True, False, False])
    coupling = _geometric_coupling(_walls_information(phi), free, fixed)
    np.testing.assert_allclose(coupling[:, 0], [math.tan(phi), 0.0], atol=1e-6)


def test_geometric_coupling_falls_back_without_geometry():
    """No information (self-calibration off), no degenerate or no free axis, or free axes the geometry does not
    constrain either: None, so the caller keeps the surface's regression."""
    info = _walls_information(0.3)
    assert _geometric_coupling(None, np.array([False, True, True]), np.array([True, False, False])) is None
    assert _geometric_coupling(info, np.ones(3, bool), np.zeros(3, bool)) is None
    assert _geometric_coupling(info, np.zeros(3, bool), np.ones(3, bool)) is None
    flat = np.zeros((3, 3))
    flat[0, 0] = 1.0  # only x is constrained: y and theta free but unconstrained
    assert _geometric_coupling(flat, np.array([False, True, True]), np.array([True, False, False])) is None


def test_stamp_line_fits_puts_wall_points_on_their_line():
    """Opt-in ``LookupTableConfig.stamp_line_fits``: a noisy wall (2 cm, simulated, seed 0) is stamped at its line
    fit, so the table's profile across it is narrow, not a plateau as wide as the wall's own noise;
    the table keeps the points where they are, and its rescaled copies keep its neighbourhoods."""
    from dataclasses import replace

    rng = np.random.default_rng(0)
    x = np.linspace(0.0, 5.0, 501)
    wall = np.stack([x, 0.02 * rng.standard_normal(len(x))], axis=1)
    cfg = LookupTableConfig(resolution=0.005, sigma=0.01)
    off = LookupTable.from_points(wall, cfg)
    on = LookupTable.from_points(wall, replace(cfg, stamp_line_fits=True))
    assert np.array_equal(on.points_xy, off.points_xy) and on.structure().linear.mean() > 0.95
    sigma = math.sqrt(0.01**2 + 0.005**2 / 12.0)  # the table's point Gaussian
    ys = np.linspace(-0.08, 0.08, 161)
    single = np.count_nonzero(np.abs(ys) < math.sqrt(2.0) * sigma)  # where one Gaussian scores above -1
    for x0 in (1.0, 2.5, 4.0):
        probe = np.stack([np.full(len(ys), x0), ys], axis=1)
        wide, narrow = np.count_nonzero(off.lookup(probe) > -1.0), np.count_nonzero(on.lookup(probe) > -1.0)
        assert narrow <= single + 3 and wide >= 1.4 * narrow, (x0, wide, narrow, single)
        assert abs(float(ys[np.argmax(on.lookup(probe))])) < 0.01
    assert on.rescaled(2.0).structure() is on.structure()


def test_geometric_coupling_with_one_free_axis():
    """Two axes flagged (a radar room's y and theta): the one free axis follows them by ``-I_fd / I_ff``."""
    info = np.array([[1.0, 0.2, 0.1], [0.2, 2.0, 0.3], [0.1, 0.3, 3.0]])
    coupling = _geometric_coupling(info, np.array([True, False, False]), np.array([False, True, True]))
    np.testing.assert_allclose(coupling, [[-0.2, -0.1]])
