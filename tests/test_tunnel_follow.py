"""The follower filter (frontends.follow): returns at a constant robot-relative place are flagged, static
scatterers are not; label-free (only the detections and dead-reckoning poses go in)."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import ConfigError, InputError
from frontends.follow import FollowerConfig, FollowerFilter, follow_votes
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel
from fgslam.slam.tunnel import TunnelSlamConfig


@pytest.fixture(scope="module")
def sim20():
    return simulate_tunnel(default_config(seed=0, length=20.0))


def _in_view(sensor):
    """The field of view of a radar looking to the robot's left, as a mask of robot-frame points."""
    return lambda p: sensor.in_view(np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0]) - np.pi / 2)


def _observe(rng, world_xy, pose, sensor, follower_xy):
    """Robot-frame detections of the static points in the field of view plus the followers, with the sensor's
    noise (the radar looks to the robot's left)."""
    rel = se2.transform_points(se2.inverse(pose), world_xy)
    pts = np.vstack([rel, follower_xy])
    r, a = np.hypot(pts[:, 0], pts[:, 1]), np.arctan2(pts[:, 1], pts[:, 0]) - np.pi / 2
    seen = sensor.in_view(r, a)
    seen[len(rel):] = True
    r, a = r[seen], a[seen]
    r = r + rng.normal(0, sensor.range_sigma, len(r))
    a = a + rng.normal(0, 1, len(a)) * sensor.azimuth_sigma(a)
    xy = np.column_stack([-r * np.sin(a), r * np.cos(a)])
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    R = np.array([[c, -s], [s, c]])
    return xy, R @ sensor.point_covariances(r, a) @ R.T


@pytest.mark.parametrize("seed", [0, 1])
def test_follower_is_flagged_and_static_points_are_not(seed) -> None:
    rng = np.random.default_rng(seed)
    sensor = RadarSensorModel()
    world = np.column_stack([rng.uniform(-20, 80, 60), rng.uniform(2, 9, 60)])
    follower = np.array([[0.0, 9.0]])  # the far wall's specular foot: always straight across
    ff = FollowerFilter(in_view=_in_view(sensor))
    flags_static, flags_follow = [], []
    for k in range(200):
        pose = np.array([0.03 * k, 0.01 * np.sin(k / 20), 0.002 * np.sin(k / 7)])
        xy, cov = _observe(rng, world, pose, sensor, follower)
        m = ff.mask(xy, cov, pose)
        if k >= 30:
            flags_static.append(m[:-1])
            flags_follow.append(m[-1])
    assert np.mean(flags_follow) > 0.9
    assert np.mean(np.concatenate(flags_static)) < 0.02


def test_standing_still_flags_nothing() -> None:
    """Without motion the two hypotheses cannot be told apart: nothing is flagged, however repeatable."""
    rng = np.random.default_rng(3)
    sensor = RadarSensorModel()
    world = np.column_stack([rng.uniform(-10, 10, 30), rng.uniform(2, 9, 30)])
    ff = FollowerFilter()
    pose = np.array([5.0, 0.0, 0.0])
    for _ in range(50):
        xy, cov = _observe(rng, world, pose, sensor, np.zeros((0, 2)))
        assert not ff.mask(xy, cov, pose).any()


def test_one_lag_votes() -> None:
    """A point that stayed put votes follow, one that moved with the world votes static; a lag too short for the
    point's own noise is not informative."""
    cov = np.broadcast_to(np.diag([0.01**2, 0.01**2]), (2, 2, 2)).copy()
    new = np.array([[1.0, 5.0], [3.0, 5.0]])
    rel = np.array([0.5, 0.0, 0.0])  # the robot moved 0.5 m forward since the old scan
    old = np.array([[1.0, 5.0], [3.5, 5.0]])  # point 0 at the same place, point 1 at rel ⊕ p
    informative, follow, static = follow_votes(new, cov, old, cov, rel, 2.5)
    assert informative.all() and follow.tolist() == [True, False] and static.tolist() == [False, True]
    informative, follow, static = follow_votes(new, cov, old, cov, np.array([0.05, 0.0, 0.0]), 2.5)
    assert not informative.any() and not follow.any() and not static.any()


def test_disabled_and_empty_scans() -> None:
    ff = FollowerFilter(FollowerConfig(enabled=False))
    assert not ff.mask(np.zeros((2, 2)), np.broadcast_to(np.eye(2), (2, 2, 2)), np.zeros(3)).any()
    ff = FollowerFilter()
    assert ff.mask(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(3)).shape == (0,)
    assert ff.mask(np.ones((1, 2)), np.eye(2)[None], np.array([1.0, 0, 0])).shape == (1,)


@pytest.mark.parametrize("kw", [dict(gate_sigmas=0.0), dict(gate_sigmas=np.nan), dict(max_lags=0),
                                dict(history=0), dict(min_votes=0), dict(min_shift_m=-1.0), dict(max_lags=2.5),
                                dict(min_votes=True)])
def test_config_rejects_bad_values(kw) -> None:
    with pytest.raises(ConfigError, match="follower filter"):
        FollowerConfig(**kw)


def test_mask_rejects_bad_input() -> None:
    ff = FollowerFilter()
    with pytest.raises(InputError, match="follower filter"):
        ff.mask(np.zeros((3, 2)), np.zeros((2, 2, 2)), np.zeros(3))
    with pytest.raises(InputError, match="follower filter"):
        ff.mask(np.zeros((1, 2)), np.eye(2)[None], np.zeros(2))
    with pytest.raises(InputError, match="finite"):
        ff.mask(np.array([[np.nan, 0.0]]), np.eye(2)[None], np.zeros(3))
    with pytest.raises(ConfigError, match="FollowerConfig"):
        FollowerFilter(config={"enabled": True})


def test_follower_filter_flags_the_wall_echo_and_not_the_scatterers(sim20) -> None:
    """Ground truth (labels only here; simulated seed 0, 20 m): the wall's specular returns are flagged, static
    point scatterers are not (car sides, whose scatterers repeat every ~0.8 m, lose a few)."""
    from frontends.follow import FollowerFilter
    from frontends.sensor import RadarSensorModel

    sim = sim20
    log, lab = sim.log, sim.labels
    kinds = np.array(sim.scene.kind_of(np.arange(len(sim.scene.kind))))
    cat = np.where(lab.klass == "true", kinds[np.maximum(lab.scatterer, 0)], lab.klass)
    slam = TunnelSlamConfig()
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source)
    from fgslam.slam.tunnel import TunnelRadarSlam

    online = TunnelRadarSlam(slam, sensor, log.mount_xyt, rail=log.rail)
    ff = FollowerFilter(in_view=online._robot_points_in_view)
    flagged = np.zeros(log.n_detections, dtype=bool)
    for k in range(log.n_scans):
        a, b = int(log.scan_starts[k]), int(log.scan_starts[k + 1])
        pts, cov = online._robot_points(log.range[a:b], log.azimuth[a:b])
        flagged[a:b] = ff.mask(pts, cov, log.odometry.poses_xyt[k])
    # while the robot stands a follower cannot be told from a static point (test_standing_still_flags_nothing)
    gt = log.groundtruth
    speed = np.hypot(*np.gradient(gt.poses_xyt[:, :2], gt.stamps, axis=0).T)
    moving = (speed > 0.2)[log.scan]
    assert flagged[(cat == "wall") & moving].mean() > 0.7, flagged[(cat == "wall") & moving].mean()
    for kind in ("fixture", "pillar", "debris"):
        assert flagged[cat == kind].mean() < 0.03, kind
    assert flagged[cat == "car"].mean() < 0.1


def test_tunnel_config_reads_and_refuses_the_follower_section() -> None:
    from fgslam.config import from_dict

    assert not from_dict(TunnelSlamConfig, {"matching": {"follower": {"enabled": False}}}).matching.follower.enabled
    with pytest.raises(ConfigError, match="follower filter"):
        from_dict(TunnelSlamConfig, {"matching": {"follower": {"max_lags": 0}}})


@pytest.mark.parametrize("scaled", [False, True])
def test_gates_dead_reckoning_raw_or_scaled_encoder(scaled) -> None:
    """``matching.scaled_dead_reckoning``: the pose the follower gate compares scans with is the raw odometry, or
    the odometry integrated increment by increment with each translation times the scale estimate of that moment."""
    from dataclasses import replace

    from fgslam.slam.tunnel import TunnelRadarSlam

    cfg = TunnelSlamConfig()
    cfg = replace(cfg, matching=replace(cfg.matching, scaled_dead_reckoning=scaled))
    slam = TunnelRadarSlam(cfg, RadarSensorModel())
    seen = []
    plain = slam._follow.mask
    slam._follow.mask = lambda pts, cov, pose: (seen.append(np.array(pose)), plain(pts, cov, pose))[1]
    odo = np.array([[1.0, 2.0, 0.3], [1.5, 2.1, 0.35], [2.2, 2.0, 0.32], [2.9, 2.3, 0.4]])
    scales = [1.0, 0.9, 0.8, 1.1]  # the scale estimate in force when each scan arrives
    none = np.zeros(0)
    for k, o in enumerate(odo):
        slam._scale = scales[k]
        slam.add_scan(0.1 * k, none, none, none, odometry_xyt=o)
    expect = [odo[0]]
    for k in range(1, len(odo)):
        inc = se2.between(odo[k - 1], odo[k])
        inc[:2] *= scales[k]
        expect.append(se2.compose(expect[-1], inc))
    np.testing.assert_allclose(np.array(seen), np.array(expect) if scaled else odo, atol=1e-12)
