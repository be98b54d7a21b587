"""The follower filter's one-call-per-scan kernel (frontends/follow.py: the finiteness test, the lag choice, the vote
counts and the history kept in flat buffers, all inside the compiled vote counter) against the numpy reference of
tests/test_follow_speed.py: the same flags bit for bit with the field of view tested in the kernel, across stops
(and steps of ``min_shift_m``), empty scans, singular and NaN covariances, a full history and scans large
enough to move and grow the buffers; a rejected scan leaves the filter as it was; the stored inverses are
``se2.inverse``'s numbers."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import InputError
from frontends.follow import FollowerConfig, FollowerFilter, RobotFieldOfView
from frontends.sensor import RadarSensorModel
from tests.test_follow_speed import _mask_ref, _scan


def _views(sensor):
    def callable_view(p):
        return sensor.in_view(np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0]))

    return RobotFieldOfView.of(sensor, (0.0, 0.0, 0.0)), callable_view


@pytest.mark.parametrize("history, big_every", [(20, 0), (5, 7), (60, 3)])
def test_kernel_lag_choice_and_history_match_numpy_code(history, big_every):
    rng = np.random.default_rng(100 + history)
    sensor = RadarSensorModel()
    view, callable_view = _views(sensor)
    cfg = FollowerConfig(history=history, max_lags=6)
    kern, call = FollowerFilter(cfg, in_view=view), FollowerFilter(cfg, in_view=callable_view)
    past: deque = deque(maxlen=cfg.history)
    static_w = np.column_stack([rng.uniform(-5, 80, 150), rng.choice([-3.0, 3.0], 150) + rng.normal(0, 0.2, 150)])
    follow_r = np.array([[6.0, 0.0], [12.0, 2.9]])
    pose = np.zeros(3)
    flagged = grown = 0
    for k in range(160):
        if 40 <= k < 50:
            step = 0.0  # a stop: no usable lag
        elif k % 11 == 0:
            step = cfg.min_shift_m  # a step of min_shift_m from the scan before (at the usable edge)
        else:
            step = rng.uniform(0.02, 0.12)
        turn = 0.0 if step == cfg.min_shift_m else rng.normal(0, 0.003)
        pose = se2.compose(pose, np.array([step, 0.0 if turn == 0.0 else rng.normal(0, 0.005), turn]))
        pts, cov = _scan(rng, sensor, pose, static_w, follow_r)
        if big_every and k % big_every == 0:  # a scan of ~700 detections: the buffers move and grow
            extra = rng.uniform([0, -10], [40, 10], (700, 2))
            pts = np.vstack([pts, extra])
            cov = np.concatenate([cov, sensor.point_covariances(np.hypot(*extra.T), np.arctan2(extra[:, 1],
                                                                                               extra[:, 0]))])
        if k % 37 == 5:
            pts, cov = pts[:0], cov[:0]  # an empty scan
        if k % 29 == 3 and len(cov):
            cov = cov.copy()
            cov[0] = 0.0  # a singular covariance (inf distance)
        cap = len(kern._buf_pts)
        got_k, got_c = kern.mask(pts, cov, pose), call.mask(pts, cov, pose)
        grown += len(kern._buf_pts) > cap
        want = _mask_ref(past, cfg, pts, cov, pose, callable_view)
        np.testing.assert_array_equal(got_k, want)
        np.testing.assert_array_equal(got_c, want)
        flagged += int(want.sum())
    assert flagged > 0
    assert grown > 0 or not big_every


def test_overflowing_covariances_decide_as_the_numpy_code():
    """Finite covariances of 1e300: their determinants overflow (inf - inf = NaN, so not > 0: an inf distance);
    the flags are the reference's."""
    rng = np.random.default_rng(5)
    sensor = RadarSensorModel()
    view, callable_view = _views(sensor)
    cfg = FollowerConfig(history=10)
    kern = FollowerFilter(cfg, in_view=view)
    past: deque = deque(maxlen=cfg.history)
    static_w = np.column_stack([rng.uniform(-5, 80, 120), rng.choice([-3.0, 3.0], 120)])
    pose = np.zeros(3)
    for k in range(40):
        pose = se2.compose(pose, np.array([0.08, 0.0, 0.0]))
        pts, cov = _scan(rng, sensor, pose, static_w, np.array([[6.0, 0.0]]))
        if k % 6 == 2 and len(cov) > 1:
            cov = cov.copy()
            cov[1] = 1e300  # finite, but its determinant overflows: inf - inf = NaN distances
        got = kern.mask(pts, cov, pose)
        with np.errstate(over="ignore", invalid="ignore"):
            want = _mask_ref(past, cfg, pts, cov, pose, callable_view)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("which", ["kernel", "callable"])
@pytest.mark.parametrize("bad", ["point", "cov", "pose", "inf"])
def test_rejected_scan_leaves_the_filter_unchanged(which, bad):
    rng = np.random.default_rng(9)
    sensor = RadarSensorModel()
    view, callable_view = _views(sensor)
    cfg = FollowerConfig(history=15)
    filt = FollowerFilter(cfg, in_view=view if which == "kernel" else callable_view)
    past: deque = deque(maxlen=cfg.history)
    static_w = np.column_stack([rng.uniform(-5, 80, 120), rng.choice([-3.0, 3.0], 120)])
    follow_r = np.array([[6.0, 0.0], [12.0, 2.9]])
    pose = np.zeros(3)
    flagged = 0
    for k in range(60):
        pose = se2.compose(pose, np.array([rng.uniform(0.02, 0.12), 0.0, rng.normal(0, 0.003)]))
        pts, cov = _scan(rng, sensor, pose, static_w, follow_r)
        if k % 9 == 4:
            p, c, q = pts.copy(), cov.copy(), pose.copy()
            value = np.inf if bad == "inf" else np.nan
            if bad in ("point", "inf"):
                p[len(p) // 2, 1] = value
            elif bad == "cov":
                c[-1, 1, 0] = value
            else:
                q[2] = value
            with pytest.raises(InputError, match="finite"):
                filt.mask(p, c, q)
        got = filt.mask(pts, cov, pose)
        want = _mask_ref(past, cfg, pts, cov, pose, callable_view)
        np.testing.assert_array_equal(got, want)
        flagged += int(want.sum())
    assert flagged > 0


def test_stored_inverses_are_se2_inverse():
    rng = np.random.default_rng(3)
    angles = np.concatenate([rng.uniform(-10, 10, 300), [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, 1e-300, 3 * np.pi / 2,
                                                          np.nextafter(np.pi, 0), -np.nextafter(np.pi, 0), 1e6]])
    poses = np.column_stack([rng.normal(0, 1e3, len(angles)), rng.normal(0, 1e-3, len(angles)), angles])
    filt = FollowerFilter(FollowerConfig(history=len(poses)))
    for p in poses:
        filt.mask(np.zeros((0, 2)), np.zeros((0, 2, 2)), p)
    want = np.array([se2.inverse(p) for p in poses])
    np.testing.assert_array_equal(filt._poses, poses)
    assert filt._inverses.tobytes() == want.tobytes()  # bit for bit, signed zeros included
