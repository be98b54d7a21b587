"""DopplerConfig.unbiased_fit: the weighted Doppler fit over-states the speed where the azimuth noise rises with
the azimuth (ARS408: 1° at 45°, 5° at 60°), because each weight uses the *measured* azimuth and so is correlated
with its noise; the unbiased refit (equal weights, errors-in-variables correction) removes that bias."""

from __future__ import annotations

import numpy as np
import pytest

from frontends.doppler import DopplerConfig, estimate_ego_velocity
from frontends.sensor import RadarSensorModel


def _mean_speed_bias(unbiased: bool, lo_deg: float, hi_deg: float, scans: int = 300) -> float:
    sens = RadarSensorModel()
    rng = np.random.default_rng(11)
    fits = []
    for _ in range(scans):
        a = np.radians(rng.uniform(lo_deg, hi_deg, 30) * rng.choice([-1, 1], 30))
        d = -np.sin(a) + rng.normal(0, 0.05, 30)  # 1 m/s along the sensor's y (across its boresight)
        am = a + rng.normal(0, 1, 30) * sens.azimuth_sigma(a)
        ev = estimate_ego_velocity(am, d, DopplerConfig(doppler_sigma=0.05, unbiased_fit=unbiased),
                                   azimuth_sigma=sens.azimuth_sigma(am), rng=rng)
        if ev.ok:
            fits.append(ev.sensor_velocity_xy[1])
    assert len(fits) > 0.9 * scans
    return float(np.mean(fits) - 1.0)


def test_unbiased_fit_removes_the_speed_bias_of_the_noisy_azimuths() -> None:
    plain, unbiased = _mean_speed_bias(False, 45, 60), _mean_speed_bias(True, 45, 60)
    assert plain > 0.002, plain  # +0.3 % measured
    assert abs(unbiased) < 0.4 * plain, (unbiased, plain)


@pytest.mark.parametrize("unbiased", [False, True])
def test_low_noise_azimuths_are_unbiased_either_way(unbiased) -> None:
    assert abs(_mean_speed_bias(unbiased, 0, 40)) < 0.0015
