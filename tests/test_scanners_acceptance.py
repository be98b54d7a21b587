"""The label-free SLAM acceptance test (fgslam.slam.scanners.cross_pose_consistency and the stop rule of
ScannerSlam.finish): a trajectory with the right relative poses scores higher than a drifted one on the same
points, the score only counts non-adjacent nearby pose pairs, and SLAM stops (odometry, flagged) when it is not
more consistent than the odometry or cannot be checked."""

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from fgslam.slam.scanners import ScannerSlamConfig, TechniquePoints, cross_pose_consistency, to_world


def _wall_points(poses_true, rng, n=200):
    """Each pose sees the same two walls (y = ±1.5 m, x in 0..12) within 4 m: points in its own platform frame."""
    wall = np.vstack([np.column_stack([np.linspace(0, 12, 600), np.full(600, s)]) for s in (-1.5, 1.5)])
    pts, pose = [], []
    for k, p in enumerate(poses_true):
        near = wall[np.hypot(wall[:, 0] - p[0], wall[:, 1] - p[1]) < 4.0]
        sel = near[rng.choice(len(near), size=min(n, len(near)), replace=False)] + rng.normal(0, 0.02, (min(n, len(near)), 2))
        c, s = np.cos(p[2]), np.sin(p[2])
        d = sel - p[:2]
        pts.append(np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]))
        pose.append(np.full(len(sel), k))
    pts, pose = np.vstack(pts), np.concatenate(pose)
    return TechniquePoints(pts, pose, np.zeros(len(pose)), np.hypot(pts[:, 0], pts[:, 1]))


def test_right_relative_poses_score_higher_than_drifted_ones():
    rng = np.random.default_rng(3)
    true = np.column_stack([np.arange(1.0, 11.0, 1.0), np.zeros(10), np.zeros(10)])
    tp = _wall_points(true, rng)
    # round trip of the platform-frame points
    back = to_world(true[tp.pose], tp.points_xy)
    assert np.all(np.minimum(np.abs(back[:, 1] - 1.5), np.abs(back[:, 1] + 1.5)) < 0.1)
    drift = true.copy()
    drift[:, 2] = 0.03 * np.arange(10)  # a heading drift of 1.7 deg per step (same positions: same pairs)
    good, n_good = cross_pose_consistency(tp, true, 2, 5.0, 0.1, 0.05)
    bad, n_bad = cross_pose_consistency(tp, drift, 2, 5.0, 0.1, 0.05)
    assert n_good == n_bad > 0
    assert good > 0.5 and bad < 0.6 * good, (good, bad)


def test_only_non_adjacent_nearby_pairs_count():
    rng = np.random.default_rng(4)
    true = np.column_stack([[1.0, 2.0, 3.0, 9.0], np.zeros(4), np.zeros(4)])
    tp = _wall_points(true, rng)
    _, pairs = cross_pose_consistency(tp, true, 2, 5.0, 0.1, 0.05)
    assert pairs == 1  # (0, 2) only: (0, 1), (1, 2), (2, 3) are adjacent; (0, 3), (1, 3) are > 5 m apart
    score, pairs = cross_pose_consistency(tp, true, 2, 0.5, 0.1, 0.05)
    assert pairs == 0 and np.isnan(score)


def test_bad_inputs():
    tp = TechniquePoints(np.zeros((3, 2)) + 1.0, np.array([0, 1, 5]), np.zeros(3), np.ones(3))
    with pytest.raises(InputError, match="points of pose 5 but only 3 poses"):
        cross_pose_consistency(tp, np.zeros((3, 3)), 2, 5.0, 0.1, 0.05)
    with pytest.raises(ConfigError, match="consistency_min_gap"):
        ScannerSlamConfig(consistency_min_gap=1)
    with pytest.raises(ConfigError, match="consistency_tolerance"):
        ScannerSlamConfig(consistency_tolerance=0.0)


@pytest.mark.slow
def test_slam_stops_with_the_reason_in_the_report_when_not_more_consistent():
    """Wiring through the driver (simulated hallway, seed 4, 5 poses): with an unreachable consistency gain, or no
    pose pair to check, SLAM returns the odometry and says why in metrics.slam."""
    from fgslam.drivers.hallway import HallwayRunConfig, run_hallway_log
    from fgslam.io.hallwaylog import ScannerMeta
    from frontends.scanners.lateration import LaterationConfig
    from frontends.sim.hallway import HallwaySimConfig, simulate_hallway_log

    log = simulate_hallway_log(HallwaySimConfig(scene="hallway", seed=4, max_poses=5,
                                                scanner=ScannerMeta(steps_per_rev=257, scans_per_pose=2)))
    base = dict(min_match_fraction=0.0, min_used_matches=0)  # let the constraint count pass: test the checks
    for over, msg in ((dict(closures=False, consistency_check=True, min_consistency_gain=100.0), "not more consistent than odometry"),
                      (dict(closures=False, consistency_check=True, consistency_max_distance=0.01), "no independent check"),
                      (dict(min_validation_pairs=1000), "no independent check"),
                      (dict(min_match_fraction=1.0, min_used_matches=1000), "too few constraints")):
        cfg = HallwayRunConfig(lateration=LaterationConfig(window_steps=10), slam=ScannerSlamConfig(**{**base, **over}))
        res = run_hallway_log(log, cfg)
        s = res.metrics["slam"]
        assert s["stopped"] and msg in s["reason"], s["reason"]
        assert np.allclose(res.slam_poses_xyt, log.odometry.poses_xyt)
        assert s["ate_rmse"] == pytest.approx(s["odometry"]["ate_rmse"])


@pytest.mark.slow
def test_room_closures_make_slam_better_than_odometry_and_each_check_can_stop_it():
    """Simulated cluttered room (seed 7, not a table seed): the closures pass the cross-validation and the SLAM
    trajectory beats the odometry; an unreachable gain or quantile stops it with its own reason."""
    from dataclasses import replace

    from fgslam.drivers.hallway import HallwayRunConfig, run_hallway_log
    from frontends.sim.hallway import simulate_family_log

    log = simulate_family_log("room_8x6_clutter", 7)
    cfg = HallwayRunConfig()
    res = run_hallway_log(log, cfg)
    s = res.metrics["slam"]
    assert not s["stopped"], s["reason"]
    assert s["closures"] >= 4 and s["validation_slam"] < s["validation_odometry"]
    assert s["ate_rmse"] < s["odometry"]["ate_rmse"]
    for over, msg in ((dict(min_validation_gain=0.999999), "not better than odometry on held-out"),
                      (dict(closure_max_distance=2.0, validation_quantile=0.999999999), "odometry not shown wrong")):
        r = run_hallway_log(log, replace(cfg, slam=replace(cfg.slam, **over)))
        assert r.metrics["slam"]["stopped"] and msg in r.metrics["slam"]["reason"], r.metrics["slam"]["reason"]
        assert np.allclose(r.slam_poses_xyt, log.odometry.poses_xyt)


def test_closure_config_is_checked():
    for bad, msg in ((dict(closure_min_gap=1), "closure_min_gap"), (dict(min_validation_pairs=1), "min_validation_pairs"),
                     (dict(min_validation_gain=1.0), "min_validation_gain"), (dict(closure_max_distance=0.0), "closure_max_distance"),
                     (dict(closure_robust="tukey"), "closure_robust")):
        with pytest.raises(ConfigError, match=msg):
            ScannerSlamConfig(**bad)


def test_pair_d2_is_zero_at_the_match_and_grows_with_the_whitened_error():
    from fgslam import se2
    from fgslam.slam.scanners import _pair_d2

    poses = np.array([[0.0, 0.0, 0.3], [1.0, 0.5, 0.1], [2.0, 1.0, -0.2]])
    z = se2.between(poses[0], poses[2])
    cov = np.diag([0.01**2, 0.02**2, np.radians(1.0) ** 2])
    pair = {"pair": (0, 2), "match": z, "cov": cov}
    assert _pair_d2(pair, poses) == pytest.approx(0.0, abs=1e-12)
    moved = poses.copy()
    moved[2] = se2.compose(poses[2], [0.02, 0.0, 0.0])  # 2 sigma along the pose's own x: d2 = 4
    assert _pair_d2(pair, moved) == pytest.approx(4.0, rel=1e-6)
    moved[2] = se2.compose(poses[2], [0.0, 0.0, np.radians(3.0)])  # 3 sigma in heading: d2 = 9
    assert _pair_d2(pair, moved) == pytest.approx(9.0, rel=1e-6)


def test_sidelobe_mask_drops_only_peaks_far_below_a_peak_at_the_same_range():
    from fgslam.slam.scanners import SidelobeConfig, sidelobe_mask

    cfg = SidelobeConfig(range_gate=0.1, margin_db=6.0)
    # floor -22 dB: two-way 44 dB; a peak more than 38 dB below a peak within 0.1 m goes
    rng = np.array([2.00, 2.05, 2.08, 3.00, 2.30])
    pw = np.array([60.0, 20.0, 23.0, 15.0, 15.0])
    keep = sidelobe_mask(rng, pw, -22.0, cfg)
    assert keep.tolist() == [True, False, True, True, True]  # 40 dB below: dropped; 37 dB: kept; other ranges kept
    assert sidelobe_mask(rng, pw, -40.0, cfg).all()  # an 80 dB floor explains none of them
    assert sidelobe_mask(np.zeros(0), np.zeros(0), -22.0, cfg).shape == (0,)
    with pytest.raises(InputError, match="4 ranges for 5"):
        sidelobe_mask(rng[:4], pw, -22.0, cfg)
    with pytest.raises(InputError, match="floor must be negative"):
        sidelobe_mask(rng, pw, 0.0, cfg)
    with pytest.raises(ConfigError, match="sidelobe"):
        SidelobeConfig(range_gate=0.0)


def _validated_with(pairs_degenerate, min_axes=2):
    """ScannerSlam._validated on hand-made closures of a 6-pose straight trajectory: each closure's match is the
    trajectory's own relative pose (SLAM predicts it exactly) and the odometry misses it by chi2 100, so the
    cross-validation passes and only the axis rule can stop it."""
    from fgslam import se2
    from fgslam.slam.scanners import ScannerConfig, ScannerSlam

    traj = np.column_stack([np.arange(6) * 1.5, np.zeros(6), np.zeros(6)])
    slam = ScannerSlam.__new__(ScannerSlam)
    slam.config = ScannerConfig(slam=ScannerSlamConfig(closure_min_axes=min_axes))
    slam._optimise = lambda closures, initial: traj
    pairs = [{"pair": (a, a + 2), "match": se2.between(traj[a], traj[a + 2]), "cov": np.diag([0.01, 100.0, 1.0]),
              "degenerate": d, "d2": {"odometry": 100.0}} for a, d in enumerate(pairs_degenerate)]
    info = {"stopped": False, "reason": ""}
    out = slam._validated(pairs, traj, info)
    return out, info


def test_closures_seen_along_one_axis_only_stop_slam():
    _, info = _validated_with([2, 2, 2, 2])
    assert info["stopped"] and "closures observe one axis each" in info["reason"], info["reason"]
    assert info["closure_max_axes"] == 1
    # one closure with two axes is enough; the rule off (1) lets single-axis closures through
    for degenerate, min_axes in (([2, 1, 2, 2], 2), ([2, 2, 2, 2], 1)):
        _, info = _validated_with(degenerate, min_axes)
        assert not info["stopped"], info["reason"]
    _, info = _validated_with([1, 1, 1, 1], 3)
    assert info["stopped"] and info["closure_max_axes"] == 2
    for bad in (0, 4):
        with pytest.raises(ConfigError, match="closure_min_axes"):
            ScannerSlamConfig(closure_min_axes=bad)


@pytest.mark.slow
def test_single_axis_hallway_closures_stop_slam_that_would_be_worse_than_odometry():
    """Simulated held-out 3 m hallway, seed 702 (the log that came out worse before the axis rule): every closure
    constrains the along-track distance only; with the rule SLAM stops with that reason, without it the optimum
    passes the cross-validation and is worse than the odometry (simulator truth)."""
    from dataclasses import replace

    from fgslam.drivers.hallway import HallwayRunConfig, _ate, revolutions
    from fgslam.slam.scanners import ScannerSlam
    from frontends.scanners.radar import FmcwRadarModel
    from frontends.sim.hallway import simulate_family_log

    log = simulate_family_log("hallway_3m_concrete_glass", 702)
    cfg = HallwayRunConfig()
    cfg = replace(cfg, slam=replace(cfg.slam, wall_headings=False))  # the closures alone (the rule's own case)
    slam = ScannerSlam(cfg, FmcwRadarModel.from_mapping(log.sensor, source=log.source), log.scanner)
    for rev, odo, _ in revolutions(log):
        slam.add_revolution(rev, odometry_xyt=odo)
    res = slam.finish()
    gt = log.groundtruth.poses_xyt
    odo_ate = _ate(log.odometry.poses_xyt, gt)["ate_rmse"]
    assert res.slam["stopped"] and "closures observe one axis each" in res.slam["reason"], res.slam["reason"]
    assert res.slam["closure_max_axes"] == 1
    assert _ate(res.slam_poses_xyt, gt)["ate_rmse"] == pytest.approx(odo_ate)
    slam.config = replace(cfg, slam=replace(cfg.slam, closure_min_axes=1))
    info = {"stopped": False, "reason": ""}
    off = slam._accept(info)
    assert not info["stopped"], info["reason"]
    assert _ate(off, gt)["ate_rmse"] > odo_ate


def _held_with(offset: float):
    """``_validated`` on four single-axis closures with ``slam.closure_hold_headings`` on; the held optimum is
    stubbed as the true track shifted by ``offset`` m along x from pose 3 on (0: the closures' own answer)."""
    from fgslam import se2
    from fgslam.slam.scanners import ScannerConfig, ScannerSlam

    traj = np.column_stack([np.arange(6) * 1.5, np.zeros(6), np.zeros(6)])
    held = traj.copy()
    held[3:, 0] += offset
    calls = []

    def optimise(closures, initial, hold_headings=False):
        calls.append(hold_headings)
        return held if hold_headings else traj

    slam = ScannerSlam.__new__(ScannerSlam)
    slam.config = ScannerConfig(slam=ScannerSlamConfig(closure_hold_headings=True))
    slam._optimise = optimise
    pairs = [{"pair": (a, a + 2), "match": se2.between(traj[a], traj[a + 2]), "cov": np.diag([0.01, 100.0, 1.0]),
              "degenerate": 2, "d2": {"odometry": 100.0}} for a in range(4)]
    info = {"stopped": False, "reason": ""}
    return slam._validated(pairs, traj, info), info, calls, held


def test_held_headings_for_single_axis_closures_are_cross_validated():
    """slam.closure_hold_headings: single-axis closures no longer stop SLAM outright; the optimum with the headings
    held is cross-validated two-fold like the closures and returned when it predicts the held-out ones better than
    the odometry, else SLAM stops with the reason (odometry returned)."""
    assert ScannerSlamConfig().closure_hold_headings is False  # opt-in (see the 2026-12-18e summary)
    out, info, calls, held = _held_with(0.0)
    assert not info["stopped"] and info["headings_held"] and info["validation_held_headings"] == pytest.approx(0.0)
    assert np.array_equal(out, held) and calls.count(True) == 3  # two folds and the final optimum
    # 2 m off on a 0.1 m closure axis: chi2 400 for each of the two closures across pose 3 (800) vs the odometry's 400
    out, info, _, _ = _held_with(2.0)
    assert info["stopped"] and "with the headings held at the chain's" in info["reason"], info["reason"]
    assert info["validation_held_headings"] == pytest.approx(800.0)


@pytest.mark.slow
def test_held_headings_return_slam_better_than_odometry_on_the_single_axis_hallway():
    """Simulated held-out 3 m hallway, seed 702 (every closure constrains the along-track distance only; the
    default stops there): with slam.closure_hold_headings the held optimum is returned, its headings are the
    chain's (within 0.002 rad) and its position RMSE is below the odometry's (measured 0.895 vs 0.910 m)."""
    from dataclasses import replace

    from fgslam.drivers.hallway import HallwayRunConfig, _ate, revolutions
    from fgslam.slam.scanners import ScannerSlam
    from frontends.scanners.radar import FmcwRadarModel
    from frontends.sim.hallway import simulate_family_log

    log = simulate_family_log("hallway_3m_concrete_glass", 702)
    cfg = HallwayRunConfig()
    cfg = replace(cfg, slam=replace(cfg.slam, closure_hold_headings=True, wall_headings=False))
    slam = ScannerSlam(cfg, FmcwRadarModel.from_mapping(log.sensor, source=log.source), log.scanner)
    for rev, odo, _ in revolutions(log):
        slam.add_revolution(rev, odometry_xyt=odo)
    res = slam.finish()
    chain = slam.trajectory()
    assert not res.slam["stopped"], res.slam["reason"]
    gt = log.groundtruth.poses_xyt
    out = res.slam_poses_xyt
    dtheta = np.abs((out[:, 2] - chain[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    assert dtheta.max() < 0.002
    assert np.abs(out[:, :2] - chain[:, :2]).max() > 0.01  # the closures moved the positions
    assert _ate(out, gt)["ate_rmse"] < _ate(log.odometry.poses_xyt, gt)["ate_rmse"]


def _tail_graph():
    """A ScannerSlam stub holding a 6-pose online graph: odometry steps 1.5 m along x with a heading step of 0.05 rad
    (the odometry), chain matches 0-1 and 1-2, and one closure (0, 3) that says pose 3 lies 0.3 m further along and
    0.1 rad less turned than the odometry has it; poses 4-5 are a tail no match or closure touches."""
    from fgslam import se2
    from fgslam.slam.scanners import ScannerConfig, ScannerSlam

    slam = ScannerSlam.__new__(ScannerSlam)
    slam.config = ScannerConfig()
    step = np.array([1.5, 0.0, 0.05])
    odo = [np.zeros(3)]
    for _ in range(5):
        odo.append(se2.compose(odo[-1], step))
    slam._odometry = dict(enumerate(odo))
    slam._closed_slam = list(range(6))
    cov = np.diag([0.05**2, 0.05**2, 0.03**2])
    slam._factors = [(k, k + 1, step, cov, "odometry") for k in range(5)]
    slam._factors += [(k, k + 1, step, cov / 4, "match") for k in (0, 1)]
    closure = {"pair": (0, 3), "match": se2.compose(se2.between(odo[0], odo[3]), [0.3, 0.0, -0.1]),
               "cov": np.diag([0.02**2, 0.02**2, 0.01**2])}
    return slam, np.array(odo), step, closure


def test_odometry_only_poses_are_the_ones_no_match_or_closure_touches():
    slam, _, _, closure = _tail_graph()
    assert slam._odometry_only([closure]) == [4, 5]
    assert slam._odometry_only([]) == [3, 4, 5]  # the first pose is held by the prior, never listed
    slam._factors.append((4, 5, np.array([1.5, 0.0, 0.05]), np.eye(3) * 1e-4, "match"))
    assert slam._odometry_only([closure]) == []


def test_an_unconstrained_tail_keeps_the_odometry_increments_from_the_last_touched_pose():
    """The reason re-anchoring the odometry-only tail would change nothing: the batch optimum moves pose 3 (the
    closure's end) but leaves the steps 3-4 and 4-5 exactly on the odometry."""
    from fgslam import se2

    slam, odo, step, closure = _tail_graph()
    out = slam._optimise([closure], odo)
    assert np.hypot(*(out[3, :2] - odo[3, :2])) > 0.1  # the closure moved its end
    for k in (3, 4):
        rel = se2.between(out[k], out[k + 1])
        assert np.allclose(rel, step, atol=1e-6), (k, rel)
    # inside the closure's span the correction is shared by the odometry steps (not kept on them)
    assert not np.allclose(se2.between(out[2], out[3]), step, atol=1e-3)
