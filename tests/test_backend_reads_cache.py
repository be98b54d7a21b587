"""The Backend's per-update read cache (pose, odometry scale, marginal covariance of one variable): each read equals a
fresh iSAM2 read of the current state, after updates, failed updates, removals, marginalisation and load, and the
update's own probe read (the back-substitution) is reused instead of asking iSAM2 again (simulated walks, seeds
given)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, UpdateError, pose_key, scale_key

SIG = np.diag([0.05, 0.03, 0.01]) ** 2


class _CountingIsam:
    """iSAM2 behind a proxy that counts the single-variable reads (everything else passes through)."""

    def __init__(self, isam):
        self._isam = isam
        self.reads = {"pose": 0, "vector": 0, "cov": 0}

    def calculateEstimatePose2(self, key):  # noqa: N802 (GTSAM's name)
        self.reads["pose"] += 1
        return self._isam.calculateEstimatePose2(key)

    def calculateEstimateVector(self, key):  # noqa: N802
        self.reads["vector"] += 1
        return self._isam.calculateEstimateVector(key)

    def marginalCovariance(self, key):  # noqa: N802
        self.reads["cov"] += 1
        return self._isam.marginalCovariance(key)

    def __getattr__(self, name):
        return getattr(self._isam, name)


def _walk(n: int, seed: int):
    rng = np.random.default_rng(seed)
    step = np.array([1.0, 0.0, np.pi / 2 / max(n // 4, 1)])
    truth = np.zeros((n, 3))
    for k in range(1, n):
        truth[k] = se2.compose(truth[k - 1], step)
    odo = se2.between(truth[:-1], truth[1:]) + rng.normal(scale=[0.05, 0.03, 0.01], size=(n - 1, 3))
    return truth, odo


def _raw(isam) -> gtsam.ISAM2:
    return isam._isam if isinstance(isam, _CountingIsam) else isam


def _assert_reads_fresh(b: Backend, scale: bool = False) -> None:
    """Every committed, live pose's read (twice: cached the second time) equals iSAM2's own read of it now."""
    isam = _raw(b.isam)
    frozen = set(b.frozen_indices.tolist())
    for k in b.indices.tolist():
        if k in frozen or not b.has_pose(k):
            continue
        fresh = isam.calculateEstimatePose2(pose_key(k))
        want = np.array([fresh.x(), fresh.y(), fresh.theta()])
        assert np.array_equal(b.pose(k), want), k
        assert np.array_equal(b.pose(k), want), k
        cov = np.asarray(isam.marginalCovariance(pose_key(k)))
        assert np.array_equal(b.marginal_covariance(k), cov), k
        assert np.array_equal(b.marginal_covariance(k), cov), k
    if scale:
        s = b.n_scale_segments - 1
        assert b.odometry_scale(s) == float(isam.calculateEstimateVector(scale_key(s))[0])


def _session(n: int = 16, seed: int = 3, scale: bool = False, config: BackendConfig | None = None):
    truth, odo = _walk(n, seed)
    b = Backend(config or BackendConfig())
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], SIG)
    if scale:
        b.add_odometry_scale(1.0, 0.05)
    b.update()
    for k in range(1, n):
        b.add_pose(k, se2.compose(b.pose(k - 1), odo[k - 1]))
        if scale:
            b.add_scaled_odometry(k - 1, k, odo[k - 1], SIG)
        else:
            b.add_odometry(k - 1, k, odo[k - 1], SIG)
        b.update()
        _assert_reads_fresh(b, scale)
    return b, truth


@pytest.mark.parametrize("scale", [False, True])
def test_reads_equal_fresh_isam_reads_after_every_update(scale):
    _session(scale=scale)


def test_a_read_after_the_update_reuses_its_probe_and_repeats_are_cached():
    truth, odo = _walk(6, 1)
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], SIG)
    b.add_odometry_scale(1.0, 0.05)
    b.update()
    b._isam = counting = _CountingIsam(b._isam)
    for k in range(1, 6):
        b.add_pose(k, se2.compose(b.pose(k - 1), odo[k - 1]))
        b.add_scaled_odometry(k - 1, k, odo[k - 1], SIG)
        b.update()
        before = dict(counting.reads)
        p = b.pose(k)  # the update's probe read this variable: no second iSAM2 read
        assert counting.reads == before
        p[:] = 99.0  # a caller's change to the returned array is not in the cache
        assert not np.array_equal(b.pose(k), p)
        b.pose(k - 1)
        b.pose(k - 1)
        b.odometry_scale()
        b.odometry_scale()
        b.marginal_covariance(k)
        b.marginal_covariance(k)
        assert counting.reads["pose"] == before["pose"] + 1
        assert counting.reads["vector"] == before["vector"] + 1
        assert counting.reads["cov"] == before["cov"] + 1
    _assert_reads_fresh(b, scale=True)


def test_reads_follow_a_loop_closure_and_its_removal():
    b, truth = _session(12, 5)
    n = 12
    before = b.pose(n - 1)
    cov_before = b.marginal_covariance(n - 1)
    fid = b.add_loop_closure(0, n - 1, se2.between(truth[0], truth[n - 1]) + np.array([0.5, -0.4, 0.2]),
                             np.diag([0.01, 0.01, 0.001]) ** 2)
    b.update()
    closed = b.pose(n - 1)
    assert not np.allclose(closed, before)  # the closure moved it: a stale cache would fail here
    assert not np.allclose(b.marginal_covariance(n - 1), cov_before)
    _assert_reads_fresh(b)
    b.remove_factors([fid])
    b.update()
    assert not np.allclose(b.pose(n - 1), closed)
    _assert_reads_fresh(b)


def test_a_failed_update_leaves_the_reads_of_the_last_good_state():
    b, _ = _session(8, 2)
    want = [b.pose(k) for k in range(8)]
    b.add_pose(20, np.zeros(3))  # no factor: refused
    with pytest.raises(UpdateError):
        b.update()
    assert all(np.array_equal(b.pose(k), w) for k, w in enumerate(want))
    _assert_reads_fresh(b)


def test_reads_after_marginalize_and_load_equal_fresh_reads(tmp_path):
    b, truth = _session(14, 7, scale=True)
    b.marginalize(range(5))
    _assert_reads_fresh(b, scale=True)
    path = b.save(tmp_path / "s.json")
    c = Backend.load(path)
    _assert_reads_fresh(c, scale=True)
    for k in range(14):
        assert np.array_equal(c.pose(k), b.pose(k)), k
    _, odo = _walk(15, 7)
    for x in (b, c):  # the next update of both: the same reads
        x.add_pose(14, se2.compose(x.pose(13), odo[13]))
        x.add_scaled_odometry(13, 14, odo[13], SIG)
        x.update()
        _assert_reads_fresh(x, scale=True)
    assert np.array_equal(b.pose(14), c.pose(14))
    assert b.odometry_scale() == c.odometry_scale()


def test_keys_composed_without_gtsam_equal_gtsam_symbols():
    from gtsam.symbol_shorthand import X

    from fgslam.backend import _is_scale
    from fgslam.factors_odometry import scale_segment

    rng = np.random.default_rng(0)
    for k in [0, 1, 255, 256, 2**32, 2**55, 2**56 - 1, *rng.integers(0, 2**56 - 1, 200, dtype=np.int64).tolist()]:
        assert pose_key(k) == X(k), k
        assert pose_key(np.int64(k)) == X(k), k
    with pytest.raises(ValueError, match="too large"):  # GTSAM's own refusal beyond its index range
        pose_key(2**56)
    keys = [X(3), scale_key(0), scale_key(7), scale_key(2**40), gtsam.symbol("b", 2), gtsam.symbol("d", 0),
            gtsam.symbol("C", 1), gtsam.symbol("x", 2**55)]
    for key in keys:
        assert _is_scale(key) == (scale_segment(key) >= 0), key
