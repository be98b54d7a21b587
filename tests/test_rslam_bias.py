"""R-SLAM matcher biases (issue 7): the fine level's half-cell lookup, the beam-tail viewpoint bias, and the
submap member uncertainty added to the match covariance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam import se2
from frontends.rslam import CorrelationMatcher, PowerMap, PowerMapConfig, RSlamConfig, RSlamFrontend
from frontends.rslam.render import Patch
from frontends.rslam.slam import _Submap
from frontends.sim.lake import LakeConfig, simulate_lake


def _blob_scene(seed=0, n=120, half=30.0):
    rng = np.random.default_rng(seed)
    blobs = rng.uniform(-half, half, (n, 2))
    amp = rng.uniform(10, 40, n)

    def scene(p):
        d2 = ((p[:, None, :] - blobs[None]) ** 2).sum(-1)
        return (amp * np.exp(-0.5 * d2 / 0.6**2)).sum(-1).astype(np.float32)

    return scene


def test_fine_level_compares_a_scan_cell_with_the_map_under_it():
    """Scan cells (0.4 m) are centred on corners of the 0.2 m map lattice. Reading the single map cell that holds the
    centre shifted the match by half a map cell (−0.1 m in x and y) whenever the zero-rotation candidate won: a
    synthetic image matched at the true heading must come back within 3 cm."""
    half = 40.0
    scene = _blob_scene(n=250, half=half)
    n = int(2 * half / 0.2) + 40
    g0 = -n // 2
    xs = (g0 + np.arange(n) + 0.5) * 0.2
    X, Y = np.meshgrid(xs, xs)
    vals = scene(np.column_stack([X.ravel(), Y.ravel()])).reshape(n, n)
    pm = PowerMap(PowerMapConfig())
    for _ in range(3):
        pm.add(Patch(g0, g0, 0.2, vals, np.ones_like(vals, bool)))
    true = np.array([0.63, -0.41, 0.0])
    for pred in (np.array([0.9, -0.2, 0.0]), np.array([0.3, -0.7, 0.0])):
        # the scan image on the 0.4 m lattice around the prediction, seen from the true pose
        m_s = int(2 * (half - 5) / 0.4)
        gx0, gy0 = -m_s // 2 + round(pred[0] / 0.4), -m_s // 2 + round(pred[1] / 0.4)
        QX, QY = np.meshgrid((gx0 + np.arange(m_s) + 0.5) * 0.4, (gy0 + np.arange(m_s) + 0.5) * 0.4)
        pts = np.column_stack([QX.ravel(), QY.ravel()])
        v = scene(se2.transform_points(se2.compose(true, se2.inverse(pred)), pts)).reshape(m_s, m_s)
        v[v < 1.0] = 0.0
        patch = Patch(gx0, gy0, 0.4, v, np.ones_like(v, bool))
        m = CorrelationMatcher().match(patch, pm, pred)
        assert np.all(np.abs(m.pose_xyt[:2] - true[:2]) < 0.03), (pred, m.pose_xyt)


@pytest.fixture(scope="module")
def lake_line():
    run = simulate_lake(LakeConfig(seed=5, rotations=44))
    return run, list(run.scans())


def _mean_error(run, scans, clip):
    gt = run.groundtruth.poses_xyt

    def rows(scan):  # true de-skew, so only the matcher and the image are under test
        p = run.motion.at(scan.times_s())
        return se2.between(p[-1], p)

    fe = RSlamFrontend(run.sensor, RSlamConfig(looks=1, submap_rotations=0, beam_clip_db=clip))

    def prepare(scan):
        return fe.prepare(scan.power, scan.azimuths_rad(run.sensor), scan.times_s()[-1], rows(scan))

    for k in range(24):
        fe.commit(prepare(scans[k]), gt[k])
    fe.finish()
    e = np.array([se2.between(gt[k], fe.match(prepare(scans[k]), gt[k]).pose_xyt)
                  for k in range(26, 44)])
    return e.mean(axis=0)


def test_beam_tails_no_longer_pull_the_match_towards_the_maps_viewpoints(lake_line):
    """A map built from earlier rotations (true poses) and the rotations that follow: in dB the 4° beam's tails
    draw ±5° arcs around each viewpoint, which pulled the match back along the track and turned it (+0.15° on this
    scene). Clipping each return to 3 dB of its peak across the beam removes most of it."""
    run, scans = lake_line
    before = _mean_error(run, scans, 0.0)
    after = _mean_error(run, scans, 3.0)
    assert math.degrees(before[2]) > 0.1 and before[0] < -0.06, before  # the effect exists on this scene
    assert abs(math.degrees(after[2])) < 0.05 and abs(after[0]) < 0.03, after


def _submap(members_xyt, joint):
    sm = _Submap(0, PowerMapConfig())
    sm.member_index = list(range(len(members_xyt)))
    sm.member_xyt = [np.asarray(p, float) for p in members_xyt]
    sm.update_joint(lambda idx: joint)
    return sm


def test_member_errors_enter_the_match_covariance_with_their_lever_arm():
    s_th = math.radians(0.3)
    joint = np.zeros((6, 6))
    joint[5, 5] = s_th**2  # member 1's heading; the anchor (member 0) exact
    sm = _submap([np.zeros(3), [20.0, 0.0, 0.0]], joint)
    z = np.array([20.0, 30.0, math.pi / 2])  # 30 m to the left of member 1, facing +y
    cov = sm.frame_covariance(z, 100.0)
    w0, w1 = 1 - math.hypot(20, 30) / 200, 1 - 30.0 / 200  # overlap weights of members 0 and 1
    w1 /= w0 + w1
    # a heading error of member 1 turns its part of the map about member 1: at 30 m it moves the scan along
    # world -x, which is the scan's body y (it faces +y)
    assert cov[2, 2] == pytest.approx(w1**2 * s_th**2, rel=1e-6)
    assert cov[1, 1] == pytest.approx(w1**2 * (30.0 * s_th) ** 2, rel=1e-6)
    assert abs(cov[0, 0]) < 1e-12


def test_an_error_common_to_the_anchor_and_its_members_cancels():
    """Members rigidly attached to the anchor (their errors are the anchor's, moved to their frames) leave the
    submap undistorted: nothing is added. Independent member errors average like a weighted mean."""
    members = [np.zeros(3), np.array([5.0, 1.0, 0.2]), np.array([9.0, 3.0, 0.4])]
    Ca = np.diag([0.04, 0.09, 1e-4])
    A = np.vstack([se2.adjoint(se2.inverse(m)) for m in members])  # ε_i = Ad(z_i^-1) ε_a
    z = np.array([12.0, 4.0, 0.5])
    assert np.allclose(_submap(members, A @ Ca @ A.T).frame_covariance(z, 100.0), 0.0, atol=1e-12)
    C = np.diag([0.01, 0.02, 1e-5])
    joint = np.zeros((9, 9))
    joint[3:6, 3:6] = joint[6:9, 6:9] = C
    cov = _submap(members, joint).frame_covariance(z, 1e9)  # equal weights
    Ad = [se2.adjoint(se2.between(z, m)) for m in members[1:]]
    assert np.allclose(cov, sum(a @ C @ a.T for a in Ad) / 9.0)


def test_backend_joint_covariance_of_an_odometry_chain():
    from fgslam.backend import Backend

    b = Backend()
    b.add_pose(0, np.zeros(3))
    b.add_prior(0, np.zeros(3), np.diag([1e-2, 1e-2, 1e-3]))
    C = np.diag([0.01, 0.04, 1e-4])
    d = np.array([1.0, 0.2, 0.05])
    p = np.zeros(3)
    for k in (1, 2):
        p = se2.compose(p, d)
        b.add_pose(k, p)
        b.add_odometry(k - 1, k, d, C)
    b.update()
    joint = b.joint_covariance([0, 2])
    z = se2.compose(d, d)
    J = np.hstack([-se2.adjoint(se2.inverse(z)), np.eye(3)])  # ε_rel = ε_2 - Ad(z^-1) ε_0
    A = se2.adjoint(se2.inverse(d))
    assert np.allclose(J @ joint @ J.T, A @ C @ A.T + C, atol=1e-9)  # the prior drops out of the relative pose
    assert np.allclose(joint[:3, :3], b.marginal_covariance(0), atol=1e-12)
