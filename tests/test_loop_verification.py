"""Loop-closure verification: closures the optimised graph contradicts are taken back, right ones stay."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import ConfigError
from frontends.loop_closure import GlobalMatch, LoopClosureConfig, LoopClosureDetector, SubmapRef

COV = np.diag([0.02, 0.02, 0.005]) ** 2


class _PresetMatcher:
    """Returns, per submap id, a preset match (stands in for CSM)."""

    def __init__(self, poses_by_submap: dict[int, np.ndarray]):
        self.poses = poses_by_submap

    def __call__(self, submap, points_xy, guess_xyt, window_xy, window_theta):
        return GlobalMatch(np.asarray(self.poses[submap.id], float), COV, 0.95)


def _ring(n=80, radius=8.0):
    """Odometry around a circle (1 cm / 0.2° per step noise model), the truth poses and a backend after update."""
    ang = np.linspace(0, 2 * np.pi * (n - 1) / n, n)
    truth = np.stack([radius * np.cos(ang), radius * np.sin(ang), se2.wrap(ang + np.pi / 2)], axis=1)
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-8)
    for k in range(1, n):
        b.add_pose(k, truth[k])
        b.add_odometry(k - 1, k, se2.between(truth[k - 1], truth[k]), np.diag([0.01, 0.01, np.deg2rad(0.2)]) ** 2)
    b.update()
    return b, truth


def _detector(truth, wrong_offset, verify=25.0):
    # the gate is opened wide so both closures get in: verification alone has to find the wrong one
    cfg = LoopClosureConfig(min_scan_gap=5, max_distance_m=10.0, min_search_radius_m=10.0, query_distance_m=0.0,
                            max_candidates=1, max_mahalanobis2=1e9, verify_mahalanobis2=verify)
    right = se2.between(truth[5], truth[75])
    wrong = se2.compose(se2.between(truth[60], truth[70]), wrong_offset)
    det = LoopClosureDetector(cfg, _PresetMatcher({0: right, 1: wrong}))
    det.add_submap(SubmapRef(0, 5, 8, np.zeros((3, 2))), truth[5, :2])
    det.add_submap(SubmapRef(1, 60, 63, np.zeros((3, 2))), truth[60, :2])
    return det


def _close_both(b, det):
    """Query scan 70 (nearest old submap: the one anchored at 60) and then 75 (nearest: the one at 5)."""
    for k, anchor in ((70, 60), (75, 5)):
        tried = det.query(b, k, np.zeros((5, 2)))
        assert [(c.anchor, c.accepted) for c in tried] == [(anchor, True)]
        b.update()


def test_wrong_closure_is_taken_back_and_right_one_stays():
    b, truth = _ring()
    det = _detector(truth, np.array([0.0, 0.6, np.deg2rad(4.0)]))
    _close_both(b, det)
    assert det.stats.accepted == 2 and len([e for e in b.edges if e.kind is EdgeKind.LOOP]) == 2
    removed = det.verify(b)
    assert removed is not None and removed.query == 70 and removed.reason == "verification"
    assert removed.residual2 > 25.0
    b.update()
    assert det.verify(b) is None  # the right closure is consistent with the graph once the wrong one is gone
    loops = [e for e in b.edges if e.kind is EdgeKind.LOOP]
    assert [(e.i, e.j) for e in loops] == [(5, 75)]
    assert det.stats.accepted == 1 and det.stats.removed_verification == 1
    assert [c.query for c in det.accepted()] == [75]


def test_consistent_closures_are_all_kept_and_zero_turns_verification_off():
    b, truth = _ring()
    det = _detector(truth, np.zeros(3))
    _close_both(b, det)
    assert det.verify(b) is None and det.stats.accepted == 2
    b2, _ = _ring()
    off = _detector(truth, np.array([0.0, 0.6, np.deg2rad(4.0)]), verify=0.0)
    _close_both(b2, off)
    assert off.verify(b2) is None and off.stats.accepted == 2


def test_residuals_are_the_factor_mahalanobis_distance():
    b, truth = _ring()
    det = _detector(truth, np.array([0.1, -0.2, 0.03]))
    _close_both(b, det)
    poses = truth.copy()
    poses[60:] = se2.compose(poses[60:], np.array([0.05, 0.02, 0.01]))  # any poses: the formula is what is checked
    live, d2 = det.residuals2(poses, b.indices)
    for n, value in zip(live, d2):
        c = det.candidates[n]
        # x_a⁻¹ x_q = z · Exp(δ), δ ~ N(0, Σ): δ = Log(z⁻¹ x_a⁻¹ x_q)
        delta = se2.log(se2.between(c.measured_xyt, se2.between(poses[c.anchor], poses[c.query])))
        assert value == pytest.approx(float(delta @ np.linalg.inv(c.cov_xyt) @ delta), rel=1e-9)
    _, at_truth = det.residuals2(truth, b.indices)  # scan 70's closure is 0.22 m / 1.7° off: about 600 at truth
    assert [c.query for c in det.accepted()] == [70, 75] and at_truth[0] > 100 and at_truth[1] < 1e-9


def test_negative_verification_threshold_is_refused():
    with pytest.raises(ConfigError, match="verify_mahalanobis2"):
        LoopClosureConfig(verify_mahalanobis2=-1.0)
