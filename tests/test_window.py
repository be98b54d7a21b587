"""Fixed-lag smoothing: :meth:`fgslam.backend.Backend.marginalize` (the first-order marginal of the frozen poses as one
LinearContainerFactor) and the tunnel radar's window (:class:`fgslam.slam.tunnel.WindowConfig`), against the full
graph on the same inputs (simulated tunnels, seeds named in each test)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, EdgeKind, Marginalization, UpdateError
from fgslam.config import from_dict
from fgslam.errors import ConfigError, InputError
from fgslam.types import Rail
from fgslam.slam.tunnel import TunnelRadarSlam, TunnelSlamConfig, WindowConfig, replay_log
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


# ---------------------------------------------------------------------- backend
def _chain(window: int | None, n: int = 60, save_at: int | None = None, tmp_path=None, frozen_seen=None,
           method: Marginalization = Marginalization.RESTART, every: int = 10, fail_at: int | None = None) -> Backend:
    """A chain with piecewise odometry scales (true scale 1/0.98) and 5-step between-factors; with ``window``,
    every ``every`` poses the poses more than ``window`` behind the newest are marginalised. ``fail_at``: one
    update with an unconstrained extra pose fails there (and is recovered from) before the real one."""
    b = Backend(BackendConfig(marginalization=method))
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.diag([1e-4] * 3))
    b.add_odometry_scale(1.0, 0.05)
    b.update()
    seg = 0
    for k in range(1, n):
        b.add_pose(k, [k * 1.0, 0.0, 0.0])
        if k % 10 == 0:
            seg += 1
            b.add_odometry_scale(None, 0.01, segment=seg)
        b.add_scaled_odometry(k - 1, k, [0.98, 0.0, 0.0], np.diag([1e-4, 1e-4, 1e-5]), segment=seg)
        if k >= 5:
            b.add_between(k - 5, k, [5.0, 0.02, 0.001], np.diag([0.01, 0.01, 0.001]))
        if fail_at == k:  # an extra pose with only a rail prior: iSAM2 finds it indeterminate, the backend replays
            b.update()
            b.add_pose(10**6, [0.0, 0.0, 0.0])
            b.add_rail_prior(10**6, Rail(np.zeros(2), 0.0, 0.05, 0.01))
            with pytest.raises(UpdateError):
                b.update()
            continue
        b.update()
        if window and k % every == 0 and k > window:
            frozen = set(b.frozen_indices.tolist())
            b.marginalize([i for i in b.indices if i not in frozen and i < k - window])
            if frozen_seen is not None:
                for i in b.frozen_indices:
                    frozen_seen.setdefault(int(i), b.pose(int(i)))
        if save_at == k:
            b = Backend.load(b.save(tmp_path / "session.json"))
    return b


def test_marginalised_chain_equals_the_full_graph_and_frozen_poses_never_move(tmp_path) -> None:
    full = _chain(None)
    seen: dict[int, np.ndarray] = {}
    win = _chain(20, frozen_seen=seen)
    assert win.n_rebases == 3 and win.n_live_poses == 30 and len(win.frozen_indices) == 30
    # the window's poses and the newest marginal equal the full graph's (first-order marginal, linear-ish chain)
    np.testing.assert_allclose(win.estimate(), full.estimate(), atol=1e-4)
    cw, cf = win.marginal_covariance(59), full.marginal_covariance(59)
    np.testing.assert_allclose(np.diag(cw), np.diag(cf), rtol=1e-3)
    np.testing.assert_allclose(cw, cf, atol=5e-5)
    np.testing.assert_allclose(win.odometry_scales(), full.odometry_scales(), atol=1e-5)
    # a frozen pose keeps, bit for bit, the estimate it had when it was frozen
    for k, pose in seen.items():
        np.testing.assert_array_equal(win.pose(k), pose)
    # the live graph holds only the window's factors (plus the marginal): far fewer than the full graph's
    assert win.n_factors < 0.6 * full.n_factors
    assert all(e.i >= 30 or e.kind is EdgeKind.PRIOR for e in win.edges)


def test_save_and_resume_across_a_rebase(tmp_path) -> None:
    straight = _chain(20)
    resumed = _chain(20, save_at=45, tmp_path=tmp_path)  # saved after the rebases at 30 and 40
    np.testing.assert_array_equal(resumed.estimate(), straight.estimate())
    np.testing.assert_array_equal(resumed.frozen_indices, straight.frozen_indices)
    np.testing.assert_array_equal(resumed.odometry_scales(), straight.odometry_scales())


def test_in_place_marginalisation_equals_the_restart() -> None:
    """Marginalization.LEAVES (time-ordered iSAM2 + marginalizeLeaves) against the restart on the same chain: the
    live estimate, the scales and the newest marginal agree to first order (different linearisation points of the
    marginal: iSAM2's own per variable vs the current estimate), the frozen marginals within 1 % (the band's
    marginal, Backend._band_marginals, against iSAM2's exact one); frozen poses keep their estimate bit for bit."""
    full = _chain(None, n=120)
    restart = _chain(20, n=120)
    seen: dict[int, np.ndarray] = {}
    leaves = _chain(20, n=120, method=Marginalization.LEAVES, frozen_seen=seen)
    assert leaves.n_rebases == 0 and leaves.n_marginalizations == restart.n_rebases == 9
    np.testing.assert_array_equal(leaves.frozen_indices, restart.frozen_indices)
    assert leaves.n_live_poses == restart.n_live_poses == 30
    np.testing.assert_allclose(leaves.estimate(), restart.estimate(), atol=2e-3)
    np.testing.assert_allclose(leaves.estimate(), full.estimate(), atol=2e-3)
    np.testing.assert_allclose(leaves.odometry_scales(), restart.odometry_scales(), atol=1e-5)
    cl, cr = leaves.marginal_covariance(119), restart.marginal_covariance(119)
    np.testing.assert_allclose(np.diag(cl), np.diag(cr), rtol=1e-3)
    np.testing.assert_allclose(cl, cr, atol=1e-4 * np.abs(cr).max())
    frozen_l = np.array([leaves.marginal_covariance(int(k)) for k in leaves.frozen_indices])
    frozen_r = np.array([restart.marginal_covariance(int(k)) for k in restart.frozen_indices])
    np.testing.assert_allclose(np.diagonal(frozen_l, axis1=1, axis2=2), np.diagonal(frozen_r, axis1=1, axis2=2),
                               rtol=1e-2)
    np.testing.assert_allclose(frozen_l, frozen_r, atol=1e-3 * np.abs(frozen_r).max())
    for k, pose in seen.items():
        np.testing.assert_array_equal(leaves.pose(k), pose)
    # the live graph: the window's factors and GTSAM's marginal factors (on the oldest live variables)
    assert all(e.i >= 90 for e in leaves.edges)
    assert np.isfinite(leaves.error()) and abs(leaves.error() - restart.error()) < 0.05 * restart.error() + 1e-6
    assert leaves.graph.size() == leaves.n_factors


def test_in_place_marginalisation_every_step_and_small_chunks() -> None:
    """Freezing one pose per update (the tunnel's default every 1 m freezes a few keyframes) ends where freezing
    ten at a time does, and never restarts iSAM2."""
    ten = _chain(20, n=80, method=Marginalization.LEAVES)
    one = _chain(20, n=80, method=Marginalization.LEAVES, every=1)
    assert one.n_rebases == 0 and one.n_marginalizations == 80 - 21
    np.testing.assert_allclose(one.estimate(), ten.estimate(), atol=2e-3)
    np.testing.assert_allclose(one.odometry_scales(), ten.odometry_scales(), atol=1e-5)


def test_in_place_marginalisation_resumes_and_recovers_bit_for_bit(tmp_path) -> None:
    """Save/load (format 3) after leaf marginalisations replays the session from its start (the records of frozen
    factors are kept for it) and continues bit for bit; so does the recovery from a failed update in between."""
    straight = _chain(20, n=90, method=Marginalization.LEAVES)
    resumed = _chain(20, n=90, method=Marginalization.LEAVES, save_at=65, tmp_path=tmp_path)
    np.testing.assert_array_equal(resumed.estimate(), straight.estimate())
    np.testing.assert_array_equal(resumed.frozen_indices, straight.frozen_indices)
    np.testing.assert_array_equal(resumed.odometry_scales(), straight.odometry_scales())
    np.testing.assert_array_equal(resumed.marginal_covariance(30), straight.marginal_covariance(30))
    np.testing.assert_array_equal(resumed.marginal_covariance(89), straight.marginal_covariance(89))
    failed = _chain(20, n=90, method=Marginalization.LEAVES, fail_at=57)
    assert not failed.has_pose(10**6)
    np.testing.assert_array_equal(failed.estimate(), straight.estimate())
    np.testing.assert_array_equal(failed.marginal_covariance(89), straight.marginal_covariance(89))


def test_in_place_marginalisation_of_no_prefix_falls_back_to_the_restart() -> None:
    """Poses that are not the oldest live ones need not be leaves: the backend restarts instead (and the
    marginal factors GTSAM left become records), with the restart's result."""
    def build(method):
        b = _chain(20, n=50, method=method)  # 0..19 frozen
        b.marginalize([35, 36])
        return b
    leaves, restart = build(Marginalization.LEAVES), build(Marginalization.RESTART)
    assert leaves.n_rebases == 1 and leaves.n_marginalizations == 3
    np.testing.assert_allclose(leaves.estimate(), restart.estimate(), atol=2e-3)
    b = leaves
    b.add_pose(50, [50.0, 0.0, 0.0])
    b.add_scaled_odometry(49, 50, [0.98, 0.0, 0.0], np.diag([1e-4, 1e-4, 1e-5]), segment=4)
    b.update()
    assert b.marginalize(list(range(20, 35))) == 15 and b.n_rebases == 1  # a prefix again: in place
    assert b.n_marginalizations == 4


def _numeric_jacobian(f, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for d in range(3):
        e = np.zeros(3)
        e[d] = eps
        cols.append((f(x0 + e) - f(x0 - e)) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("frozen_end", ["i", "j"])
def test_a_between_to_a_frozen_pose_is_a_prior_with_the_frozen_covariance_carried_over(frozen_end) -> None:
    b = Backend(BackendConfig())
    for k, x in enumerate([[0.0, 0.0, 0.0], [1.0, 0.1, 0.2], [2.0, 0.3, 0.4]]):
        b.add_pose(k, x)
    b.add_prior(0, [0.0, 0.0, 0.0], np.diag([0.01, 0.02, 0.003]))
    b.add_between(0, 1, [1.0, 0.1, 0.2], np.diag([0.01, 0.01, 0.001]))
    b.add_between(1, 2, [1.0, 0.1, 0.2], np.diag([0.01, 0.01, 0.001]))
    b.update()
    b.marginalize([0])
    xa, cov_a = b.pose(0), b.marginal_covariance(0)
    z = np.array([1.5, -0.2, 0.3])
    cz = np.diag([0.004, 0.002, 0.0005])
    if frozen_end == "i":
        fid = b.add_between(0, 2, z, cz)
        prior = se2.compose(xa, z)
        # x_2 = x_a Exp(ξ) z  ->  tangent at the prior: Log(prior⁻¹ x_a Exp(ξ) z)
        J = _numeric_jacobian(lambda xi: se2.log(se2.between(prior, se2.compose(se2.compose(xa, se2.exp(xi)), z))),
                              np.zeros(3))
        want = cz + J @ cov_a @ J.T
    else:
        fid = b.add_between(2, 0, z, cz)
        prior = se2.compose(xa, se2.inverse(z))
        # x_2 = x_a Exp(ξ) Exp(-δ) z⁻¹ (δ the measurement noise, ξ the frozen pose's)
        J = _numeric_jacobian(lambda xi: se2.log(se2.between(prior, se2.compose(se2.compose(xa, se2.exp(xi)),
                                                                                 se2.inverse(z)))), np.zeros(3))
        want = J @ (cz + cov_a) @ J.T
    edge = next(e for e in b.edges if e.id == fid)
    assert edge.kind is EdgeKind.PRIOR and edge.i == 2 and edge.frozen_from == 0
    np.testing.assert_allclose(edge.measured_xyt, prior, atol=1e-12)
    np.testing.assert_allclose(edge.covariance, want, rtol=1e-6, atol=1e-12)
    b.update()


def test_marginalize_refuses_bad_requests() -> None:
    b = Backend(BackendConfig())
    for k in range(3):
        b.add_pose(k, [float(k), 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-4)
    b.add_between(0, 1, [1.0, 0.0, 0.0], np.eye(3) * 1e-2)
    b.add_between(1, 2, [1.0, 0.0, 0.0], np.eye(3) * 1e-2)
    with pytest.raises(InputError, match="staged"):
        b.marginalize([0])
    b.update()
    with pytest.raises(InputError, match="stay live"):
        b.marginalize([0, 1, 2])
    with pytest.raises(InputError, match="does not exist"):
        b.marginalize([7])
    assert b.marginalize([0, 1]) == 2
    with pytest.raises(InputError, match="frozen"):
        b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3))
    with pytest.raises(InputError, match="both poses are frozen"):
        b.add_between(0, 1, [1.0, 0.0, 0.0], np.eye(3))
    with pytest.raises(InputError, match="frozen"):
        b.marginalize([1])
    with pytest.raises(InputError, match="frozen"):
        b.joint_covariance([1, 2])
    marginal = [fid for fid, r in b._records.items() if r.spec is not None and r.spec["type"] == "marginal"]
    assert len(marginal) == 1
    with pytest.raises(InputError, match="marginal of the frozen poses"):
        b.remove_factors(marginal)


# ---------------------------------------------------------------------- the tunnel radar's window
@pytest.mark.parametrize("data, message", [
    ({"length_m": -1.0}, "length_m must be >= 0"),
    ({"every_m": 0.0}, "every_m must be > 0"),
    ({"length_m": "far"}, "expected a number"),
    ({"length_m": True}, "expected a number"),
    ({"every_m": float("nan")}, "finite"),
])
def test_bad_window_config_is_a_one_line_config_error(data, message) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        from_dict(TunnelSlamConfig, {"window": data})
    assert "\n" not in str(info.value)


@pytest.fixture(scope="module")
def tunnel20():
    return simulate_tunnel(default_config(seed=0, length=20.0)).log  # simulated, seed 0, 20 m straight


def _run_with_live_count(log, cfg: TunnelSlamConfig):
    slam = TunnelRadarSlam(cfg, RadarSensorModel.from_meta(log.sensor), log.mount_xyt, rail=log.rail)
    live, frozen_priors, frozen_seen = 0, 0, {}
    for k in range(log.n_scans):
        rows = log.scan_rows(k)
        est = slam.add_scan(log.scan_stamps[k], log.range[rows], log.azimuth[rows], log.rcs[rows], log.doppler[rows],
                            log.odometry.poses_xyt[k])
        if est.keyframe:
            b = slam.backend
            live = max(live, b.n_live_poses)
            frozen_priors = max(frozen_priors, sum(e.frozen_from is not None for e in b.edges))
            for i in b.frozen_indices[len(frozen_seen):]:
                frozen_seen[int(i)] = b.pose(int(i))
    return slam.finish(), live, frozen_priors, frozen_seen


def test_tunnel_window_matches_the_full_graph_with_a_bounded_live_graph(tunnel20) -> None:
    from fgslam.drivers.tunnel import radar_metrics

    base = TunnelSlamConfig()
    full = replay_log(tunnel20, dataclasses.replace(base, window=WindowConfig(length_m=0.0)))
    # the default window is longer than this run: the full graph, exactly
    default = replay_log(tunnel20, base)
    np.testing.assert_array_equal(default.trajectory.poses_xyt, full.trajectory.poses_xyt)
    assert default.backend.n_marginalizations == 0
    leaves = dataclasses.replace(base, backend=dataclasses.replace(base.backend, marginalization=Marginalization.LEAVES))
    win, live, _, seen = _run_with_live_count(tunnel20, dataclasses.replace(leaves, window=WindowConfig(5.0, 2.0)))
    n_keys = full.backend.n_poses
    assert win.backend.n_marginalizations >= 5 and len(win.backend.frozen_indices) > 0.5 * n_keys
    assert win.backend.n_rebases == 0  # LEAVES marginalises in place
    assert live < 0.5 * n_keys  # at most ~7 m of keyframes are live at once, of 20 m
    d = radar_metrics(win.trajectory, tunnel20.groundtruth, tunnel20.rail.direction, rail=tunnel20.rail)
    f = radar_metrics(full.trajectory, tunnel20.groundtruth, tunnel20.rail.direction, rail=tunnel20.rail)
    assert abs(d["error_x"] - f["error_x"]) < 0.02 and abs(d["rmse_y"] - f["rmse_y"]) < 0.002
    # the keyframes still live at the end equal the full graph's within 2 cm; frozen ones never moved after freezing
    order = np.argsort(win.backend.indices)
    keys_w, keys_f = win.backend.estimate()[order], full.backend.estimate()[np.argsort(full.backend.indices)]
    live_rows = ~np.isin(np.sort(win.backend.indices), win.backend.frozen_indices)
    assert np.abs(keys_w[live_rows, :2] - keys_f[live_rows, :2]).max() < 0.02
    for k, pose in seen.items():
        np.testing.assert_array_equal(win.backend.pose(k), pose)


def test_shuttle_revisits_frozen_submaps_through_priors() -> None:
    """Shuttle 0 -> 12 -> 6 -> 20 m (simulated, seed 1): with a 4 m window the submaps met again on the way back
    and out again are anchored on frozen keyframes, so their closures become priors; the run stays as accurate as
    the full graph."""
    from fgslam.drivers.tunnel import radar_metrics

    log = simulate_tunnel(default_config(seed=1, variant="shuttle", length=20.0)).log
    base = TunnelSlamConfig()
    full = replay_log(log, dataclasses.replace(base, window=WindowConfig(length_m=0.0)))
    win, _, frozen_priors, _ = _run_with_live_count(log, dataclasses.replace(base, window=WindowConfig(4.0, 1.0)))
    assert win.loop_closure["accepted"] > 0 and frozen_priors > 0
    d = radar_metrics(win.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
    f = radar_metrics(full.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
    assert d["error_x"] < f["error_x"] + 0.05 and d["rmse_y"] < f["rmse_y"] + 0.005
