"""The member split's opt-in weighting of the members' fits by their own claimed noise (``MatcherConfig.
weigh_member_fits``; simulated, seeded)."""

from __future__ import annotations

import numpy as np
import pytest

from frontends.csm import _excess_covariance
from frontends.sim.csm_pairs import reference_case


def _draws(rng, s_true, noise):
    return np.stack([rng.multivariate_normal(np.zeros(3), c + s_true) for c in noise])


S_TRUE = np.array([[4e-3, 1e-3, 2e-4], [1e-3, 9e-3, -3e-4], [2e-4, -3e-4, 4e-4]])  # sigmas 6.3 cm, 9.5 cm, 1.1 deg


def test_excess_covariance_weighs_each_draw_by_its_own_noise():
    """Half the draws have a metre-sized noise along a random direction (a member fit its overlap barely
    constrains): the maximum-likelihood excess is the true one (within 25 % per axis), where the plain second moment
    minus the mean noise (the former estimator) is off by more than 3x on some axis (here: negative)."""
    rng = np.random.default_rng(5)
    noise = []
    for p in range(400):
        c = 1e-6 * np.eye(3)
        if p % 2:
            u = rng.normal(size=3)
            c = c + 1.0 * np.outer(u, u) / (u @ u)
        noise.append(c)
    noise = np.array(noise)
    y = _draws(rng, S_TRUE, noise)
    s = _excess_covariance(y, noise)
    np.testing.assert_allclose(np.diag(s), np.diag(S_TRUE), rtol=0.25)
    assert np.all(np.linalg.eigvalsh(s) >= -1e-15)
    plain = y.T @ y / len(y) - noise.mean(axis=0)
    assert np.max(np.abs(np.diag(plain) - np.diag(S_TRUE)) / np.diag(S_TRUE)) > 3.0


def test_excess_covariance_leaves_an_unmeasured_direction_at_zero():
    """No draw measures x (noise 1e6 there): the excess stays zero along x and is found in y and theta; draws whose
    noise already explains them give no excess at all."""
    rng = np.random.default_rng(6)
    noise = np.tile(np.diag([1e6, 1e-6, 1e-8]), (300, 1, 1))
    s = _excess_covariance(_draws(rng, S_TRUE, noise), noise)
    assert s[0, 0] < 1e-9 and abs(s[0, 1]) < 1e-6
    np.testing.assert_allclose(np.diag(s)[1:], np.diag(S_TRUE)[1:], rtol=0.25)
    quiet = np.tile(np.diag([1e-2, 1e-2, 1e-4]), (300, 1, 1))
    y = np.stack([rng.multivariate_normal(np.zeros(3), c) for c in quiet])
    assert np.trace(_excess_covariance(y, quiet)) < 0.1 * np.trace(quiet[0])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [7, 23])
def test_weighted_member_fits_calibrate_radar_submaps_on_looked_at_seeds(seed):
    """Radar submaps (8 members, 5-15 cm / 1-2 deg jitter; the bench's looked-at seeds 7 and 23, n = 30): with
    ``weigh_member_fits`` NEES mean in [2, 4.5] and p95 < 12; with the default plain moments (main 90e1508's
    numbers, 1.83 / 7.0 and 1.47 / 4.2) conservative, mean below 2: pairwise fits sharing one wall read metres of
    misalignment as the members' matching error."""
    def nees(**matcher):
        rng = np.random.default_rng(seed)
        return np.array([reference_case("radar_submap", rng).match(**matcher)[1] for _ in range(30)])

    weighted = nees(weigh_member_fits=True)
    assert 2.0 <= weighted.mean() <= 4.5, weighted.mean()
    assert np.percentile(weighted, 95) < 12.0, np.percentile(weighted, 95)
    assert nees().mean() < 2.0


def test_weighted_split_is_cached_apart_and_kept_by_rescaled_tables():
    """The two estimators are cached under their own keys (a table serves matchers with either setting), and a
    rescaled copy keeps both (the same points, the same members)."""
    from frontends.csm import LookupTable, LookupTableConfig

    rng = np.random.default_rng(7)
    case = reference_case("radar_submap", rng)
    table = LookupTable.from_points(case.points_xy, LookupTableConfig(resolution=case.resolution), case.cov_xy,
                                    case.member_ids)
    plain, weighted = table.member_split(), table.member_split(weighted=True)
    assert not np.allclose(plain[1], weighted[1])
    assert table.member_split() is plain and table.member_split(True) is weighted
    copy = table.rescaled(2.0)
    assert copy.member_split() is plain and copy.member_split(True) is weighted
