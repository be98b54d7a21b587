"""FMCW sensor model of seed paper 002: resolution, target merging, SNR-dependent range noise, Swerling RCS."""

import numpy as np
import pytest

from fgslam.errors import InputError
from frontends.scanners.radar import BeamPattern, FmcwRadarModel, Swerling, swerling_factor


def _profile_peaks(model, ranges, snr_db, seed=0):
    rng = np.random.default_rng(seed)
    n = len(ranges)
    return model.detect(np.zeros(n, dtype=np.int64), np.asarray(ranges, float), 10 ** (np.asarray(snr_db, float) / 10),
                        np.arange(n), 1, rng)


def test_resolution_is_c0_over_2b():
    m = FmcwRadarModel()
    assert m.resolution == pytest.approx(0.5996, abs=1e-4)
    assert m.min_range == m.resolution


def test_targets_closer_than_resolution_merge_and_separated_ones_do_not():
    m = FmcwRadarModel(range_sigma_floor=0.0)
    merged = _profile_peaks(m, [3.0, 3.0 + 0.4 * m.resolution], [40, 40])
    assert len(merged["range"]) == 1
    assert 3.0 < merged["range"][0] < 3.0 + 0.4 * m.resolution  # one return between the two
    apart = _profile_peaks(m, [3.0, 3.0 + 2.0 * m.resolution], [40, 40])
    assert len(apart["range"]) == 2
    assert np.allclose(np.sort(apart["range"]), [3.0, 3.0 + 2.0 * m.resolution], atol=0.03)
    # the dominant object of each peak is its own target
    assert set(apart["label"]) == {0, 1}


def test_minimum_range_and_threshold():
    m = FmcwRadarModel()
    assert len(_profile_peaks(m, [0.4], [50])["range"]) == 0  # closer than Δd
    assert len(_profile_peaks(m, [5.0], [m.detect_snr_db - 3])["range"]) == 0  # below threshold


def test_range_noise_follows_snr():
    m = FmcwRadarModel(range_sigma_floor=0.0)
    assert m.range_sigma(40.0) < m.range_sigma(20.0)
    assert m.range_sigma(20.0) == pytest.approx(m.resolution / np.sqrt(2 * 100.0))
    rng = np.random.default_rng(3)
    n = 4000
    det = m.detect(np.arange(n), np.full(n, 4.0), np.full(n, 10 ** 2.0), np.zeros(n, dtype=np.int64), n, rng)
    assert np.std(det["range"]) == pytest.approx(m.range_sigma(20.0), rel=0.1)


@pytest.mark.parametrize("case", list(Swerling))
def test_swerling_factors_have_unit_mean_and_chi2_variance(case):
    f = swerling_factor(case, (200_000,), np.random.default_rng(1))
    assert f.mean() == pytest.approx(1.0, abs=0.01)
    expected_var = 0.0 if case.dof == 0 else 2.0 / case.dof
    assert f.var() == pytest.approx(expected_var, abs=0.02)


def test_beam_pattern_half_power_and_floor():
    b = BeamPattern(40.0, -30.0)
    assert b.gain_db(np.radians(20.0)) == pytest.approx(-3.01, abs=0.01)
    assert b.gain_db(np.pi) == -30.0


def test_bad_sensor_mapping_is_one_line_error():
    with pytest.raises(InputError, match="unknown sensor keys"):
        FmcwRadarModel.from_mapping({"bandwith_hz": 1e8})
    with pytest.raises(InputError, match="max_range"):
        FmcwRadarModel(max_range=0.3)
