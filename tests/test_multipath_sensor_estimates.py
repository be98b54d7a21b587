"""The sensor as the log shows it: azimuth/range noise from persistent scatterers and the detection model of the hit
ratio (threshold, fluctuation, per-cycle cap), against the simulator's true values, plus bad inputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from frontends.multipath import (
    DetectionModel,
    MultipathConfig,
    classify_detections,
    estimate_detection_model,
    estimate_sensor_noise,
    visible_scan_counts,
)
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


def _sim(scale: float, cap: int = 0, seed: int = 11):
    cfg = default_config(seed=seed, length=30.0)
    return simulate_tunnel(replace(cfg, detection=replace(cfg.detection, azimuth_sigma_scale=scale,
                                                          max_detections=cap)))


def _classify(sim):
    log = sim.log
    return classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt, log.mount_xyt,
                               RadarSensorModel.from_meta(log.sensor), MultipathConfig(), track_direction=0.0)


@pytest.fixture(scope="module")
def inflated():
    """Seed 11 (never used to choose a setting), 30 m, true azimuth noise 1.6x the table in meta.yaml, at most 16
    detections per cycle."""
    sim = _sim(1.6, cap=16)
    return sim, _classify(sim)


def test_azimuth_noise_scale_and_range_sigma_from_the_log(inflated):
    """Label-free estimate within 15 % of the simulator's true scale (1.6) and range sigma (0.10 m). On the family
    report seeds (ground-truth poses, 50 m) the estimator read 1.07-1.19 for a true 1.0 (neighbouring scatterers
    in one cluster) and 1.63-1.76 for a true 1.67-1.76 (harsh); 15 % covers that bias and a shorter run."""
    _, c = inflated
    assert c.noise is not None
    assert abs(c.noise.azimuth_scale / 1.6 - 1.0) < 0.15, c.noise
    assert abs(c.noise.range_sigma / 0.10 - 1.0) < 0.15, c.noise
    assert c.noise.n_clusters >= 10


def test_datasheet_noise_is_not_inflated():
    """True noise = the table: the estimate stays near 1 (the classifier never narrows the table below it)."""
    c = _classify(_sim(1.0))
    assert c.noise is not None and 0.85 < c.noise.azimuth_scale < 1.25, c.noise


def test_detection_model_finds_the_cap_and_the_floors(inflated):
    sim, c = inflated
    log = sim.log
    dm = c.detection
    assert dm is not None and dm.cap == 16
    counts = np.bincount(log.scan, minlength=log.n_scans)
    capped = counts == 16
    assert np.array_equal(np.isfinite(dm.floor_db), capped)
    k = int(np.flatnonzero(capped)[0])
    assert dm.floor_db[k] == log.rcs[log.scan == k].min()
    # a 0 dBsm point target at 10 m has SNR 16 dB against a 10 dB threshold in the simulator: the weakest
    # detectable RCS at 10 m is near -6 dBsm (the low quantile reads it 1-3 dB high, more with a cap)
    assert -8.0 < dm.threshold_db < -1.0, dm
    assert 2.0 < dm.fluctuation_db < 4.5  # simulator: 3 dB (truncated by the threshold)


def test_no_cap_without_one():
    c = _classify(_sim(1.0))
    assert c.detection is not None and c.detection.cap == 0 and not np.any(np.isfinite(c.detection.floor_db))


def test_detection_probability_follows_the_radar_equation():
    dm = DetectionModel(threshold_db=-6.0, fluctuation_db=3.0, floor_db=np.array([-np.inf, 5.0]))
    # at the threshold: 0.5; at twice the range the threshold is 40 log10(2) = 12.04 dB higher
    assert np.isclose(dm.probability(-6.0, 10.0, 0), 0.5)
    assert np.isclose(dm.probability(-6.0 + 40 * np.log10(2), 20.0, 0), 0.5)
    assert np.isclose(dm.probability(-3.0, 10.0, 0), 0.8413, atol=1e-4)  # one fluctuation sigma above
    # a capped scan reports nothing much below its weakest detection
    assert np.isclose(dm.probability(5.0, 10.0, 1), 0.5)
    assert dm.probability(-3.0, 10.0, 1) < 0.01


def test_expected_counts_with_a_certain_detection_equal_the_view_counts():
    model = RadarSensorModel()
    rng = np.random.default_rng(2)
    n = 200
    sensors = np.column_stack([np.linspace(0, 40, n), np.zeros(n), np.full(n, np.pi / 2)])
    pts = np.column_stack([rng.uniform(-20, 60, 500), rng.uniform(-5, 30, 500)])
    counts = visible_scan_counts(pts, sensors, model)
    sure = DetectionModel(-200.0, 1.0, np.full(n, -np.inf))
    np.testing.assert_allclose(visible_scan_counts(pts, sensors, model, detection=sure, rcs_db=np.zeros(500)),
                               counts, atol=1e-9)
    weak = DetectionModel(-6.0, 3.0, np.full(n, -np.inf))
    exp = visible_scan_counts(pts, sensors, model, detection=weak, rcs_db=np.full(500, -14.0))
    assert np.all(exp <= counts + 1e-9) and exp.sum() < 0.2 * counts.sum()


def test_weak_real_scatterer_is_not_sparse_with_the_detection_model():
    """A -12 dBsm scatterer 8 m from the track, detected only where its SNR allows (within ~10 m of range, in
    view up to 16 m), is a rare scatterer for the plain hit ratio but a regular one against its expected
    detections."""
    from frontends.multipath import scattering_signature, visibility_hit_ratio
    from fgslam.grid import GridSpec

    model = RadarSensorModel()
    n = 400
    xs = np.linspace(-20, 20, n)
    sensors = np.column_stack([xs, np.zeros(n), np.full(n, np.pi / 2)])
    target = np.array([0.05, 8.05])
    rng_to = np.hypot(*(target[None, :] - sensors[:, :2]).T)
    dm = DetectionModel(-6.0, 3.0, np.full(n, -np.inf))
    pd = dm.probability(-12.0, rng_to, np.arange(n))
    hit = np.random.default_rng(0).uniform(size=n) < pd
    scan = np.flatnonzero(hit)
    pts = np.tile(target, (len(scan), 1))
    sig = scattering_signature(scan, pts, sensors, 0.1, spec=GridSpec(-30.0, -10.0, 0.1, 600, 200))
    plain = visibility_hit_ratio(sig, scan, sensors, model, neighbourhood=0)
    expected = visibility_hit_ratio(sig, scan, sensors, model, neighbourhood=0, detection=dm,
                                    rcs_db=np.full(len(scan), -12.0))
    assert plain[0] < 0.08 < 0.5 < expected[0] < 2.0, (plain[0], expected[0])


def test_bad_inputs_are_refused():
    model = RadarSensorModel()
    sen = np.zeros((3, 3))
    with pytest.raises(InputError, match="too few|only"):
        estimate_sensor_noise(np.zeros(4, int), np.ones(4), np.zeros(4), sen, model, np.ones(4, bool))
    with pytest.raises(InputError, match="differ in length"):
        estimate_sensor_noise(np.zeros(4, int), np.ones(3), np.zeros(4), sen, model, np.ones(4, bool))
    with pytest.raises(ConfigError):
        estimate_sensor_noise(np.zeros(4, int), np.ones(4), np.zeros(4), sen, model, np.ones(4, bool), link=0.0)
    with pytest.raises(InputError, match="too few persistent"):
        estimate_detection_model(np.zeros(4, int), np.ones(4), np.zeros(4), 1, np.ones(4, bool), np.zeros(4, int))
    with pytest.raises(ConfigError):
        estimate_detection_model(np.zeros(4, int), np.ones(4), np.zeros(4), 1, np.ones(4, bool), np.zeros(4, int),
                                 threshold_quantile=0.7)
    with pytest.raises(InputError, match="RCS values"):
        visible_scan_counts(np.zeros((2, 2)), sen, model, detection=DetectionModel(-6, 3, np.zeros(3)),
                            rcs_db=np.zeros(3))
    with pytest.raises(ConfigError):
        MultipathConfig(noise_min_theta_deg=-1.0)


def test_classification_falls_back_to_the_datasheet_when_nothing_persists():
    """Three scans of scattered clutter: no persistent scatterer, so no estimate (the table is used), no error."""
    rng = np.random.default_rng(3)
    scan = np.repeat(np.arange(3), 20)
    c = classify_detections(scan, rng.uniform(2, 20, 60), rng.uniform(-0.8, 0.8, 60), rng.normal(0, 3, 60),
                            np.column_stack([np.arange(3.0), np.zeros(3), np.zeros(3)]), np.zeros(3),
                            RadarSensorModel(), MultipathConfig(use_walls=False))
    assert c.noise is None and c.detection is None and len(c.classes) == 60
