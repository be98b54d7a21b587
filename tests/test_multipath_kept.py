"""Keeping true detections in the multipath classifier (issue 14): the shadow gate's range-excess limit, the
behind-the-wall margin scaled by each detection's own position noise, the censored-mean correction of a cell's
RCS, the matching-weight floor of the revision, bad settings, and true kept / precision on a small simulated scene
of a held-out family against its labels."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.errors import ConfigError
from fgslam.slam.multipath import MultipathRunConfig, matching_weights
from frontends.multipath import (Classification, DetectionClass, Evidence, MultipathConfig, RevisionMode, Wall,
                                 behind_walls, classify_detections, shadowed_by_stronger, untruncated_mean)
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import family_config, simulate_tunnel


def _shadow(r, q, max_excess=np.inf):
    r, q = np.asarray(r, float), np.asarray(q, float)
    a = np.radians(np.full(len(r), 30.0))
    return shadowed_by_stronger(np.zeros(len(r), dtype=np.int64), r, a, q, np.full(len(r), np.radians(1.0)),
                                3.0, 2.0, 0.5, 0.0, max_excess=max_excess)


def test_shadow_range_excess_limit():
    # a strong return at 4 m and a weaker one at 10 m on the same ray: 6 m farther is no eq.-4 image of it
    assert _shadow([4.0, 10.0], [10.0, 0.0]).tolist() == [False, True]
    assert _shadow([4.0, 10.0], [10.0, 0.0], max_excess=3.0).tolist() == [False, False]
    # 2 m farther still is
    assert _shadow([4.0, 6.0], [10.0, 0.0], max_excess=3.0).tolist() == [False, True]
    # the margin still applies below the limit
    assert _shadow([4.0, 4.3], [10.0, 0.0], max_excess=3.0).tolist() == [False, False]


def test_behind_wall_margin_grows_with_the_detections_position_noise():
    wall = (Wall(np.array([0.0, 1.0]), 9.0, -50.0, 50.0, 100),)  # the line y = 9 between x = -50 and 50
    sen = np.zeros((3, 2))
    pts = np.array([[8.0, 9.7], [0.0, 9.7], [8.0, 12.0]])
    sig_a = np.full(3, 0.05)  # rad
    plain = behind_walls(pts, sen, wall, 0.5)
    assert plain.tolist() == [True, True, True]
    scaled = behind_walls(pts, sen, wall, 0.5, 0.1, sig_a, 3.0)
    # (8, 9.7): r = 12.6 m seen 39.5 deg off the normal -> σ along the normal 0.41 m, 3σ = 1.22 m > 0.7 m: kept;
    # (0, 9.7): straight at the wall -> σ = σ_r = 0.1 m, margin stays 0.5 m; (8, 12): 3 m beyond: flagged
    assert scaled.tolist() == [False, True, True]
    un = 9.7 / np.hypot(8.0, 9.7)
    sig_n = np.sqrt((0.1 * un) ** 2 + (np.hypot(8.0, 9.7) * 0.05) ** 2 * (1 - un**2))
    assert 3 * sig_n == pytest.approx(1.222, abs=1e-3)


def test_behind_the_whole_line_of_a_wall():
    # the wall y = 9 was fitted over x in [-5, 5] only; a point beyond it at x = 20 crosses the line past that
    # stretch: behind the fitted wall only with whole_line
    wall = (Wall(np.array([0.0, 1.0]), 9.0, -5.0, 5.0, 100),)
    pts = np.array([[20.0, 12.0], [0.0, 12.0], [20.0, 8.0]])
    sen = np.array([[18.0, 0.0], [0.0, 0.0], [18.0, 0.0]])
    assert behind_walls(pts, sen, wall, 0.5).tolist() == [False, True, False]
    assert behind_walls(pts, sen, wall, 0.5, whole_line=True).tolist() == [True, True, False]


def test_untruncated_mean_recovers_a_censored_normal():
    rng = np.random.default_rng(3)
    mus, lims = np.array([-13.5, 0.0, -5.0, 4.0]), np.array([-7.4, -7.0, -5.0, -30.0])
    obs = []
    for mu, lim in zip(mus, lims):
        x = rng.normal(mu, 4.0, 400_000)
        obs.append(x[x > lim].mean())
    got = untruncated_mean(np.array(obs), lims, 4.0)
    np.testing.assert_allclose(got, mus, atol=0.05)
    # not finite: passed through
    assert np.isinf(untruncated_mean(np.array([np.inf]), np.array([0.0]), 4.0)[0])


def _classification(classes, weight, evidence):
    m = len(classes)
    return Classification(np.array(classes, dtype=object), np.array(weight, float), np.array(evidence, np.int64),
                          np.zeros(m), np.zeros(m), (), RevisionMode.STMR, {}, None, None)


def test_matching_weights_floor():
    T, R, F = DetectionClass.TRUE, DetectionClass.RELIABLE_FALSE, DetectionClass.FALSE
    c = _classification([T, R, F, F, F], [1.0, 0.4, 0.0, 0.0, 0.0],
                        [0, Evidence.SPARSE, Evidence.SPARSE, Evidence.SPARSE | Evidence.NARROW_ANGLE,
                         Evidence.SPARSE | Evidence.SHADOWED])
    assert matching_weights(c).tolist() == [1.0, 0.4, 0.0, 0.0, 0.0]
    assert matching_weights(c, 0.1).tolist() == [1.0, 0.4, 0.1, 0.1, 0.0]
    assert matching_weights(c, 0.1, physical=True).tolist() == [1.0, 0.4, 0.1, 0.1, 0.1]


@pytest.mark.parametrize("field, value", [("shadow_max_excess", float("nan")), ("shadow_max_excess", 0.3),
                                          ("shadow_max_excess", -1.0), ("wall_margin_sigmas", -1.0),
                                          ("wall_margin_sigmas", float("nan"))])
def test_bad_kept_settings_are_config_errors(field, value):
    with pytest.raises(ConfigError, match=f"multipath.{field}"):
        MultipathConfig(**{field: value})


@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_bad_weight_floor_is_a_config_error(value):
    with pytest.raises(ConfigError, match="weight_floor"):
        MultipathRunConfig(weight_floor=value)


@pytest.fixture(scope="module")
def harsh_scene():
    """A 20 m scene of the held-out ``harsh`` family (seed 4991: never used to choose a setting)."""
    return simulate_tunnel(family_config("harsh", 4991, "straight", length=20.0))


def test_range_excess_and_wall_noise_keep_more_true_detections_on_a_held_out_scene(harsh_scene):
    """The defaults ``shadow_max_excess`` 3 m and ``wall_margin_sigmas`` 3 (chosen on tuned-on layouts with a harsh
    sensor; 50 m, +0.006 true kept, +0.009 precision, -0.001 recall) against the former no limit / fixed margin:
    the share of true detections kept must rise by at least 0.002 on the same detections, precision must not drop
    by more than 0.005 and recall by more than 0.01."""
    log, lab = harsh_scene.log, harsh_scene.labels
    model = RadarSensorModel.from_meta(log.sensor)

    def rates(config):
        c = classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt,
                                log.mount_xyt, model, config, track_direction=log.rail.direction)
        flag = c.classes == DetectionClass.FALSE
        real = lab.klass == "true"
        ghosts = np.isin(lab.klass, ("multipath", "clutter", "mirror"))
        return (np.sum(flag & ~real) / max(flag.sum(), 1), np.sum(flag & ghosts) / max(ghosts.sum(), 1),
                float(np.mean(~flag[real])))

    p0, r0, k0 = rates(MultipathConfig(shadow_max_excess=float("inf"), wall_margin_sigmas=0.0))
    p1, r1, k1 = rates(MultipathConfig())
    assert k1 >= k0 + 0.002, (k0, k1)
    assert p1 >= p0 - 0.005, (p0, p1)
    assert r1 >= r0 - 0.01, (r0, r1)
    # the censored-mean cell RCS keeps the weak road scatterers (more true kept); its recall cost is why it is off
    _, _, k2 = rates(MultipathConfig(detection_truncation=True))
    assert k2 >= k1 + 0.002, (k1, k2)
    # only in front of the walls' whole lines it keeps them too
    _, _, k3 = rates(MultipathConfig(detection_truncation=True, truncation_in_front=True))
    assert k3 >= k1 + 0.002, (k1, k3)
