"""The online tunnel radar SLAM fed scan by scan: equal to the driver's replay, bad input, read calls without side
effects, the one-scan shadow gate, and the online multipath mode against the simulator's labels (simulated)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam.drivers.tunnel import run_log
from fgslam.errors import InputError
from fgslam.slam.multipath import OnlineMultipathConfig, run_online
from fgslam.slam.tunnel import ShadowGateConfig, TunnelRadarSlam, TunnelSlamConfig, _shadowed_one_scan
from frontends.multipath import shadowed_by_stronger
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def sim():
    return simulate_tunnel(default_config(seed=3, length=3.0))  # simulated, seed 3


def _slam(log, cfg=None):
    return TunnelRadarSlam(cfg or TunnelSlamConfig(), RadarSensorModel.from_meta(log.sensor), log.mount_xyt,
                           rail=log.rail)


def _feed(slam, log, k):
    rows = log.scan_rows(k)
    return slam.add_scan(log.scan_stamps[k], log.range[rows], log.azimuth[rows], log.rcs[rows], log.doppler[rows],
                         log.odometry.poses_xyt[k])


def test_scan_by_scan_equals_the_driver_and_reads_have_no_side_effects(sim) -> None:
    """Feeding the scans by hand, with trajectory()/map() read after every keyframe, gives exactly the driver's
    trajectory; the answers flag one keyframe per ``scans_per_frame`` scans; a read twice is the same."""
    log = sim.log
    ref = run_log(log, TunnelSlamConfig())
    slam = _slam(log)
    keys = []
    for k in range(log.n_scans):
        est = _feed(slam, log, k)
        assert est.pose_xyt.shape == (3,) and est.cov_xyt.shape == (3, 3)
        if est.keyframe:
            keys.append(est.key)
            t1, t2 = slam.trajectory(), slam.trajectory()
            assert len(t1) == k + 1
            np.testing.assert_array_equal(t1.poses_xyt, t2.poses_xyt)
            np.testing.assert_array_equal(t1.poses_xyt[k], est.pose_xyt)
            assert np.all(np.linalg.eigvalsh(est.cov_xyt) > 0)
            if k == 29:
                slam.map()
    spf = TunnelSlamConfig().scans_per_frame
    assert keys == list(range(0, log.n_scans - spf + 1, spf))
    res = slam.finish()
    np.testing.assert_array_equal(res.trajectory.poses_xyt, ref.trajectory.poses_xyt)
    assert (res.n_matches, res.n_rejected) == (ref.n_matches, ref.n_rejected)


def test_estimates_track_the_truth_while_running(sim) -> None:
    """The per-call answer (before the final interpolation) stays near the true pose (simulated, 3 m)."""
    log = sim.log
    slam = _slam(log)
    err = [np.abs(_feed(slam, log, k).pose_xyt[:2] - log.groundtruth.poses_xyt[k, :2]).max() for k in range(log.n_scans)]
    assert max(err) < 0.1, max(err)


def test_bad_inputs_are_input_errors_and_leave_the_object_usable(sim) -> None:
    log = sim.log
    slam = _slam(log)
    _feed(slam, log, 0)
    odo = log.odometry.poses_xyt[1]
    t = log.scan_stamps[1]
    with pytest.raises(InputError, match="range_m has NaN"):
        slam.add_scan(t, [1.0, np.nan], [0.0, 0.1], [0.0, 0.0], odometry_xyt=odo)
    with pytest.raises(InputError, match="azimuth_rad has 1"):
        slam.add_scan(t, [1.0, 2.0], [0.0], [0.0, 0.0], odometry_xyt=odo)
    with pytest.raises(InputError, match="does not increase"):
        slam.add_scan(log.scan_stamps[0] - 0.1, [], [], [], odometry_xyt=odo)
    with pytest.raises(InputError, match="weights"):
        slam.add_scan(t, [1.0], [0.0], [0.0], odometry_xyt=odo, weights=[1.5])
    with pytest.raises(InputError, match="odometry_xyt missing"):
        slam.add_scan(t, [1.0], [0.0], [0.0])
    with pytest.raises(InputError, match="odometry_xyt must be 3"):
        slam.add_scan(t, [1.0], [0.0], [0.0], odometry_xyt=[0.0, 1.0])
    assert slam.n_scans == 1
    est = slam.add_scan(t, [], [], [], odometry_xyt=odo)  # an empty scan is fine
    assert np.all(np.isfinite(est.pose_xyt))
    for k in range(2, log.n_scans):
        _feed(slam, log, k)
    assert len(slam.finish().trajectory) == log.n_scans
    with pytest.raises(InputError, match="after finish"):
        _feed(slam, log, 0)


def test_too_short_run_is_an_input_error(sim) -> None:
    slam = _slam(sim.log)
    _feed(slam, sim.log, 0)
    with pytest.raises(InputError, match="at least 2"):
        slam.finish()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 40), st.integers(0, 2**31 - 1))
def test_one_scan_shadow_gate_equals_the_log_wide_gate(n, seed) -> None:
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.5, 20.0, n)
    a = np.round(rng.uniform(-0.3, 0.3, n), 2)  # rounded: ties in azimuth
    q = np.where(rng.random(n) < 0.1, np.nan, rng.normal(0.0, 5.0, n))
    sig = rng.uniform(0.002, 0.05, n)
    c = ShadowGateConfig()
    ref = shadowed_by_stronger(np.zeros(n, dtype=int), r, a, q, sig, c.sigmas, c.window_deg, c.margin, c.rcs_db)
    np.testing.assert_array_equal(_shadowed_one_scan(r, a, q, sig, c), ref)


def test_online_multipath_weights_beat_no_revision() -> None:
    """Online STMR on a simulated 10 m tunnel (seed 4): the weight the matcher gives to detections labelled false is
    far below their share among all detections (no revision gives every detection weight 1)."""
    sim = simulate_tunnel(default_config(seed=4, length=10.0))
    res = run_online(sim.log, OnlineMultipathConfig())
    is_true = np.asarray(sim.labels.klass) == "true"
    w = res.weights
    assert w.shape == (sim.log.n_detections,) and np.all((w >= 0) & (w <= 1))
    share_false_all = 1.0 - is_true.mean()
    share_false_weighted = float(w[~is_true].sum() / w.sum())
    assert share_false_weighted < 0.6 * share_false_all, (share_false_weighted, share_false_all)
    assert float(w[is_true].mean()) > 0.5  # most true detections are kept
    assert set(np.unique(res.classes)) <= {"true", "reliable_false", "false"}
    assert len(res.trajectory) == sim.log.n_scans and np.all(np.isfinite(res.trajectory.poses_xyt))
