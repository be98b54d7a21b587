"""A table rescaled by the measured variance factor is stamped at the walls' line fits (simulated, seeded; issue 15,
benchmarks/results/csm_calibration.md 2026-12-18 g)."""

from __future__ import annotations

import math

import numpy as np

from fgslam.slam.laser import LaserSlamConfig
from fgslam.slam.tunnel import MatchingConfig
from frontends.csm import LookupTable, LookupTableConfig, MatcherConfig
from frontends.sim.csm_pairs import reference_case


def _nees(kind: str, seed: int, n: int, **matcher) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    nees, factor = [], []
    for _ in range(n):
        r, value = reference_case(kind, rng).match(**matcher)
        nees.append(value)
        factor.append(r.variance_factor)
    return np.array(nees), np.array(factor)


def test_laser_room_rescaled_at_line_fits_is_calibrated():
    """Laser room, 2000-point reference with 2 cm noise and no per-point covariances, seed 25 (a looked-at seed:
    the rule was chosen on seeds 1-25, so this is not a held-out check), 30 matches, default settings: every match
    measures a variance factor > 1.25 and searches a rescaled table. Stamped at the noisy points (the rule before,
    ``rescale_at_line_fits=False``) the max over each wall's points is a plateau as wide as the reference's noise
    on top of the measured scale: conservative, NEES mean 1.52. Stamped at the line fits: 2.58 (target [2, 4.5])."""
    on, factor = _nees("laser_room", 25, 30)
    off, _ = _nees("laser_room", 25, 30, rescale_at_line_fits=False)
    assert np.all(factor > 1.25)
    assert 2.0 <= on.mean() <= 4.5 and np.percentile(on, 95) < 12.0, (on.mean(), np.percentile(on, 95))
    assert off.mean() < 2.0, off.mean()


def test_rescaled_line_fit_table_is_its_own_cached_copy():
    """``rescaled(f, stamp_line_fits=True)`` is cached apart from ``rescaled(f)``, keeps the points and the
    neighbourhoods, and across a noisy wall (2 cm, seed 0) scores like one Gaussian of the rescaled variance around
    the fitted line instead of the plateau of the points' envelope."""
    rng = np.random.default_rng(0)
    x = np.linspace(0.0, 5.0, 501)
    wall = np.stack([x, 0.02 * rng.standard_normal(len(x))], axis=1)
    table = LookupTable.from_points(wall, LookupTableConfig(resolution=0.005))
    plain, lines = table.rescaled(36.0), table.rescaled(36.0, stamp_line_fits=True)
    assert plain is not lines and table.rescaled(36.0, stamp_line_fits=True) is lines
    assert lines.config.stamp_line_fits and not plain.config.stamp_line_fits
    assert np.array_equal(lines.points_xy, table.points_xy) and lines.structure() is table.structure()
    var = 36.0 * 0.005**2 / 12.0  # the rescaled point Gaussian (no sigma, no covariances: the cell rounding)
    ys = np.linspace(-0.06, 0.06, 121)
    single = np.count_nonzero(np.abs(ys) < math.sqrt(2.0 * var))  # where one such Gaussian scores above -1
    n_line, n_plain = [], []
    for x0 in np.arange(0.5, 4.51, 0.1):  # profiles across the wall (a column meets one or a few points)
        probe = np.stack([np.full(len(ys), x0), ys], axis=1)
        n_line.append(np.count_nonzero(lines.lookup(probe) > -1.0))
        n_plain.append(np.count_nonzero(plain.lookup(probe) > -1.0))
    # measured on seeds 0-5: line profiles at most the single Gaussian's 25 samples, the envelope 1.6-1.7x wider
    assert max(n_line) <= single + 3, (max(n_line), single)
    assert np.mean(n_plain) >= 1.4 * np.mean(n_line), (np.mean(n_plain), np.mean(n_line))


def test_pipelines_pin_the_points_stamping():
    """The tunnel and laser pipelines were not measured with the line-fit stamping: they keep the rule before."""
    assert MatcherConfig().rescale_at_line_fits
    assert not MatchingConfig().matcher.rescale_at_line_fits
    assert not LaserSlamConfig().matcher.rescale_at_line_fits
