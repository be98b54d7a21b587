"""slam.wall_headings: the heading of every scan pose measured from the direction of its walls (modulo 90 degrees)
against the first pose's, cross-validated against the odometry before it enters the optimum (issue 17)."""

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import ConfigError
from fgslam.slam.scanners import ScannerConfig, ScannerSlam, ScannerSlamConfig, wall_direction
from frontends.scan import Scan


def _room_points(rng, heading: float, n: int = 300, clutter: float = 0.0) -> np.ndarray:
    """Points on the four walls of a 6 x 3 m room seen from its centre by a platform facing ``heading`` (platform
    frame), 0.02 m noise; ``clutter`` share of the points uniform in the room."""
    t = rng.uniform(-1, 1, n)
    side = rng.integers(0, 4, n)
    world = np.where(side[:, None] < 2, np.column_stack([3.0 * t, np.where(side == 0, 1.5, -1.5)]),
                     np.column_stack([np.where(side == 2, 3.0, -3.0), 1.5 * t]))
    world += rng.normal(0, 0.02, world.shape)
    m = rng.random(n) < clutter
    world[m] = rng.uniform([-3, -1.5], [3, 1.5], (int(m.sum()), 2))
    c, s = np.cos(heading), np.sin(heading)
    return world @ np.array([[c, -s], [s, c]])  # world -> platform: R(-heading) applied to row vectors


def test_wall_direction_finds_the_walls_modulo_90_degrees():
    rng = np.random.default_rng(0)
    for heading_deg in (0.0, 17.3, -30.0, 62.0, 89.6):
        d = np.degrees(wall_direction(_room_points(rng, np.radians(heading_deg), clutter=0.2)))
        assert 0.0 <= d < 90.0
        # the walls lie at -heading in the platform frame
        err = (d + heading_deg + 45.0) % 90.0 - 45.0
        assert abs(err) <= 0.5, (heading_deg, d)
    assert np.isnan(wall_direction(np.zeros((1, 2))))


def _stub(true_headings, odo_headings, clutter_pose=None):
    """A ScannerSlam stub: poses 1.5 m apart along x with the given true and odometry headings; each pose's scan is
    the room's walls seen at its true heading (pose ``clutter_pose``: lines 30 degrees off the walls)."""
    rng = np.random.default_rng(1)
    n = len(true_headings)
    slam = ScannerSlam.__new__(ScannerSlam)
    slam.config = ScannerConfig(slam=ScannerSlamConfig(wall_headings=True))
    slam._closed_slam = list(range(n))
    odo = np.column_stack([np.arange(n) * 1.5, np.zeros(n), odo_headings])
    slam._odometry = dict(enumerate(odo))
    slam._scans = {k: Scan(_room_points(rng, true_headings[k] + (np.radians(30) if k == clutter_pose else 0.0)))
                   for k in range(n)}
    cov = np.diag([0.075**2, 0.075**2, 0.045**2])
    slam._factors = [(k, k + 1, se2.between(odo[k], odo[k + 1]), cov, "odometry") for k in range(n - 1)]
    return slam, odo


def test_wall_headings_measure_the_true_headings_and_drop_a_pose_without_walls():
    """The odometry drifts 1 degree per pose (bias) while the platform keeps facing along the walls: each pose's
    measured heading is the true one (0) within 0.5 degrees, whatever the drift; a pose whose strongest lines are
    30 degrees off the walls lies beyond the 10 degree gate and is left out."""
    n = 9
    true = np.zeros(n)
    odo_h = np.radians(np.arange(n) * 1.0)
    slam, odo = _stub(true, odo_h, clutter_pose=4)
    info = {}
    priors = slam._wall_heading_priors(odo, info)
    assert [k for k, _ in priors] == [0, 1, 2, 3, 5, 6, 7, 8]  # the first pose: its odometry heading (the frame's)
    assert info["wall_headings"] == 8 and info["wall_headings_rejected"] == 1
    assert np.abs(np.degrees([h for _, h in priors])).max() < 0.5


def test_wall_headings_are_cross_validated_against_the_odometry_and_pull_the_optimum():
    """With a 2 degree/pose odometry drift the headings reject the odometry and predict each other (kept); the
    optimum's headings then follow them instead of the odometry. Odometry without drift, or drifting 1 degree/pose
    (a spread of +-4 degrees about the walls' frame, 3-degree headings), is not rejected: the headings are dropped."""
    n = 9
    slam, odo = _stub(np.zeros(n), np.radians(np.arange(n) * 2.0))
    info = {}
    priors = slam._wall_heading_priors(odo, info)
    kept = slam._validated_headings(priors, odo, odo, info)
    assert kept == priors
    assert info["wall_validation_odometry"] > info["wall_validation_limit"]
    assert info["wall_validation_slam"] < info["wall_validation_odometry"]
    slam._wall_priors = kept
    out = slam._optimise([], odo)
    assert np.degrees(odo[-1, 2]) == pytest.approx(16.0)
    # the odometry still pulls (its noise model, 2.6 degrees a step, is the same size as the headings' 3)
    assert np.abs(out[1:, 2]).max() < 0.25 * odo[-1, 2]
    for drift in (0.0, 1.0):
        slam, odo = _stub(np.zeros(n), np.radians(np.arange(n) * drift))
        assert slam._validated_headings(slam._wall_heading_priors(odo, {}), odo, odo, {}) == []


def test_wall_heading_config_is_checked():
    assert ScannerSlamConfig().wall_headings is True  # default since session 12 (2026-12-18g_slam_summary.md)
    for bad in ({"wall_heading_sigma_deg": 0.0}, {"wall_heading_gate_deg": 45.0}, {"wall_heading_gate_deg": -1.0}):
        with pytest.raises(ConfigError, match="wall_heading"):
            ScannerSlamConfig(**bad)


@pytest.mark.slow
def test_wall_headings_turn_the_worse_narrow_hallway_into_a_better_one():
    """Simulated 1.5 m hallway, seed 1206 (tuning material since session 12: the default returned SLAM worse than
    the odometry, every closure right on its axes but nothing observing the heading drift of the odometry's yaw
    bias): with the wall headings the returned trajectory is better than the odometry, without them worse."""
    from dataclasses import replace

    from fgslam.drivers.hallway import HallwayRunConfig, _ate, revolutions
    from frontends.scanners.radar import FmcwRadarModel
    from frontends.sim.hallway import simulate_family_log

    log = simulate_family_log("hallway_1.5m_studs_frames", 1206)
    cfg = HallwayRunConfig()
    slam = ScannerSlam(cfg, FmcwRadarModel.from_mapping(log.sensor, source=log.source), log.scanner)
    for rev, odo, _ in revolutions(log):
        slam.add_revolution(rev, odometry_xyt=odo)
    slam.finish()
    gt = log.groundtruth.poses_xyt
    odo_ate = _ate(log.odometry.poses_xyt, gt)["ate_rmse"]
    out = {}
    for on in (False, True):
        slam.config = replace(cfg, slam=replace(cfg.slam, wall_headings=on))
        info = {"stopped": False, "reason": ""}
        traj = slam._accept(info)
        assert not info["stopped"], info["reason"]
        out[on] = _ate(traj, gt)["ate_rmse"]
    assert info["wall_headings"] >= 10 and info["wall_validation_odometry"] > info["wall_validation_limit"]
    assert out[False] > odo_ate > out[True]
