"""The online two-sensor scanner SLAM (fgslam.slam.scanners.ScannerSlam) and its replay driver: one revolution
per call, the same points as the whole-log front-ends, map extent from the data, plain F1, the shadow filter,
SLAM that stops (flagged) instead of returning a trajectory worse than odometry, and bad inputs."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.io.hallwaylog import RIG_LATERATION, HallwayScene, ScannerMeta
from fgslam.drivers.hallway import HallwayRunConfig, revolutions, run_hallway_log
from fgslam.slam.scanners import (
    ScannerConfig,
    ScannerMapConfig,
    ScannerRevolution,
    ScannerSlam,
    ScannerSlamConfig,
    Technique,
    shadow_mask,
)
from frontends.scanners.cycles import cycle_table
from frontends.scanners.evaluate import MapEvalConfig, map_quality
from frontends.scanners.lateration import LaterationConfig, lateration_points
from frontends.scanners.radar import FmcwRadarModel
from frontends.sim.hallway import HallwaySimConfig, simulate_hallway_log

pytestmark = pytest.mark.slow  # simulated hallways: tens of seconds of CPU

SMALL = ScannerMeta(steps_per_rev=257, scans_per_pose=2)
LAT = LaterationConfig(window_steps=10)


@pytest.fixture(scope="module")
def small_log():
    return simulate_hallway_log(HallwaySimConfig(scene="hallway", seed=4, max_poses=5, scanner=SMALL))


def _replay(log, cfg=None):
    slam = ScannerSlam(cfg or ScannerConfig(lateration=LAT), FmcwRadarModel.from_mapping(log.sensor), log.scanner)
    answers = [slam.add_revolution(rev, odometry_xyt=odo, known_xyt=gt) for rev, odo, gt in revolutions(log)]
    return slam, answers


def test_one_answer_per_revolution_and_state_between_calls(small_log):
    slam, answers = _replay(small_log)
    assert len(answers) == small_log.n_poses * SMALL.scans_per_pose
    # a pose closes with its last revolution: the answer names it and carries its estimate
    closed = [a.pose_index for a in answers[1::2]]
    assert closed == list(range(small_log.n_poses))
    assert np.allclose(answers[1].pose_xyt, small_log.odometry.poses_xyt[0])  # the first pose = first odometry pose
    assert all(np.all(np.isfinite(a.pose_xyt)) and np.all(np.isfinite(a.cov_xyt)) for a in answers[1::2])
    with pytest.raises(dataclasses.FrozenInstanceError):
        answers[0].pose_index = 3
    assert slam.trajectory().shape == (small_log.n_poses, 3)


def test_per_revolution_front_end_equals_the_whole_log_front_end(small_log):
    slam, _ = _replay(small_log)
    whole = lateration_points(cycle_table(small_log, RIG_LATERATION), FmcwRadarModel.from_mapping(small_log.sensor), LAT)
    online = slam.lateration_candidates()
    assert len(online.pose) == len(whole.pose)
    key = lambda lp: np.lexsort((lp.points_xy[:, 1], lp.points_xy[:, 0], lp.pose))
    a, b = key(online), key(whole)
    assert np.allclose(online.points_xy[a], whole.points_xy[b])
    assert np.array_equal(online.accepted[a], whole.accepted[b])
    assert np.array_equal(np.sort(online.rows, axis=0), np.sort(whole.rows, axis=0))


def test_map_extent_comes_from_the_measurements_not_the_scene(small_log):
    cfg = HallwayRunConfig(lateration=LAT, slam=ScannerSlamConfig(enabled=False))
    with_scene = run_hallway_log(small_log, cfg)
    no_scene = run_hallway_log(dataclasses.replace(small_log, scene=None), cfg)
    assert with_scene.spec == no_scene.spec
    spec = with_scene.spec
    for tp in with_scene.points.values():
        poses = small_log.groundtruth.poses_xyt[tp.pose]
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        wx = poses[:, 0] + c * tp.points_xy[:, 0] - s * tp.points_xy[:, 1]
        wy = poses[:, 1] + s * tp.points_xy[:, 0] + c * tp.points_xy[:, 1]
        _, _, inside = spec.cell_of(np.column_stack([wx, wy]))
        assert inside.all()  # every mapped point is inside the grid
    assert "recall_range_m" in with_scene.metrics["evaluation"]


def test_f1_uses_the_plain_tolerance_without_half_cell_slack():
    scene = HallwayScene("wall", np.array([[0.0, 0.0, 10.0, 0.0]]), ("w",), ("plaster",), materials={"plaster": {}})
    spec = GridSpec(0.0, 0.0, 0.1, 100, 10)  # cell centres at y = 0.05, 0.15, ...
    prob = np.zeros(spec.shape)
    prob[1, :] = 0.9  # centres 0.15 m from the wall: inside 0.2 m
    prob[2, :] = 0.9  # centres 0.25 m: outside 0.2 m (inside 0.2 + half a 0.1 m cell diagonal)
    m = map_quality(spec, prob, scene, np.array([[5.0, 1.0, 0.0]]), MapEvalConfig(tolerance=0.2))
    assert m["precision"] == pytest.approx(0.5)


def test_shadow_filter_drops_returns_behind_the_first_surface():
    cfg = ScannerMapConfig(shadow_filter=True)
    wall = np.column_stack([np.full(5, 1.0), np.linspace(-0.01, 0.01, 5)])  # 5 returns at 1 m, bearing 0
    ghost = np.array([[2.2, 0.0]])  # a double reflection behind it
    other = np.array([[0.0, 3.0]])  # a lone far return on another bearing
    pts = np.vstack([wall, ghost, other])
    keep = shadow_mask(pts, np.zeros(len(pts), np.int64), cfg)
    assert keep[:5].all() and not keep[5] and keep[6]
    keep2 = shadow_mask(pts, np.array([0, 0, 0, 0, 0, 1, 0]), cfg)
    assert keep2[5]  # the same point seen from another pose is not shadowed


def test_slam_stops_and_returns_the_odometry_when_no_match_is_trusted(small_log):
    cfg = HallwayRunConfig(lateration=LAT, slam=ScannerSlamConfig(gate_chi2=1e-9))
    res = run_hallway_log(small_log, cfg)
    s = res.metrics["slam"]
    assert s["stopped"] and "too few constraints" in s["reason"] and s["used_matches"] == 0
    assert np.allclose(res.slam_poses_xyt, small_log.odometry.poses_xyt)
    # nothing passed the gate, so the report lists every pose after the first as placed by the odometry alone
    assert s["closures"] == 0 and s["odometry_only_poses"] == list(range(1, small_log.n_poses))


@pytest.mark.parametrize("seed", [4, 7])
def test_slam_is_never_worse_than_odometry(seed):
    """The baseline SLAM claims to beat: the log's odometry. Either SLAM is better, or it stops (odometry)."""
    log = simulate_hallway_log(HallwaySimConfig(scene="hallway", seed=seed, max_poses=6, scanner=SMALL))
    s = run_hallway_log(log, HallwayRunConfig(lateration=LAT)).metrics["slam"]
    if s["stopped"]:
        assert s["ate_rmse"] == pytest.approx(s["odometry"]["ate_rmse"])
    else:
        assert s["ate_rmse"] < s["odometry"]["ate_rmse"], s


def test_bad_inputs_are_one_line_input_errors(small_log):
    slam = ScannerSlam(ScannerConfig(lateration=LAT), FmcwRadarModel.from_mapping(small_log.sensor), small_log.scanner)
    revs = list(revolutions(small_log))
    rev, odo, gt = revs[2]
    slam.add_revolution(rev, odo, gt)
    checks = [
        (lambda: slam.add_revolution(revs[0][0], revs[0][1]), "never decrease"),
        (lambda: slam.add_revolution(revs[3][0], odometry_xyt=[0.0, 1.0]), "odometry_xyt must be 3 finite"),
        (lambda: slam.add_revolution(revs[3][0], known_xyt=[0.0, np.nan, 0.0]), "known_xyt must be 3 finite"),
        (lambda: ScannerRevolution(0, 0, np.zeros(3), np.zeros(3), np.zeros(3), np.ones(2), np.zeros(3), np.zeros(3)),
         "step has 3 entries, range has 2"),
        (lambda: ScannerRevolution(0, 0, np.zeros(1), np.zeros(1), np.zeros(1), np.array([-1.0]), np.zeros(1), np.zeros(1)),
         "range must be finite and > 0"),
        (lambda: slam.add_revolution(dataclasses.replace(revs[3][0], scan=7)), "outside 0..1"),
        (lambda: slam.add_revolution(ScannerRevolution(1, 1, np.array([999]), np.zeros(1, int), np.zeros(1, int), np.ones(1),
                                                       np.zeros(1), np.zeros(1, int))), "step outside"),
    ]
    for call, msg in checks:
        with pytest.raises(InputError, match=msg) as exc:
            call()
        assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="gate_chi2"):
        ScannerSlamConfig(gate_chi2=0.0)
    with pytest.raises(ConfigError, match="technique"):
        ScannerSlamConfig(technique=Technique.RAW_BEAM)
