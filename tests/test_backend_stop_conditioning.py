"""Issue 13/16: the default 5 km run (simulated, seed 2) stopped with an indeterminate ``UpdateError`` at the first
keyframe of a stop (benchmarks/results/memory.md, 2026-12-18 f and g). The mechanism at the backend, in miniature:
the along-track position is known to metres only (here a 3 m prior; in the tunnel the featureless walls), and a
stop's near-zero odometry increment has the 0.5 mm floor sigma of ``OdometryConfig.sigma_x_min``. GTSAM's Cholesky
(``choleskyPartial``) refuses a clique when the last two diagonal entries of its R differ by 2^12 or more, a test of
scale, not of rank, so it refuses this well-posed system. The backend then re-runs the update on QR and keeps it
when the new variables are determined (``BackendConfig``, ``factorization``); QR alone would also accept a truly
rank-deficient system, so that check also runs on every QR update."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fgslam.backend import Backend, BackendConfig, Marginalization, UpdateError, UpdateFailure
from fgslam.types import Rail

RAIL = Rail(np.zeros(2), 0.0, 0.04, 0.006)


def _stop(config: BackendConfig | None = None, step: float = 0.0013, sigma_x: float = 5e-4) -> Backend:
    """Pose 0 with a 3 m along-track prior (rail-like 4 cm / 6 mrad across), then one scaled odometry increment."""
    b = Backend(config)
    b.add_pose(0, [4166.0, 0.0, 0.0])
    b.add_prior(0, [4166.0, 0.0, 0.0], np.diag([3.0, 0.04, 0.006]) ** 2)
    b.add_odometry_scale(1.0, 0.05)
    b.update()
    b.add_pose(1, [4166.0 + step, 0.0, 0.0])
    b.add_scaled_odometry(0, 1, [step, 0.0, 0.0], np.diag([sigma_x, 6.7e-3, 3.4e-3]) ** 2)
    b.update()
    return b


def test_a_stop_with_weak_along_track_position_updates():
    # a stop: 1.3 mm over the keyframe, along-track sigma at the 0.5 mm floor (R ratio ~6,000 > 4,096)
    b = _stop()
    assert b.pose(1)[0] == pytest.approx(4166.0013, abs=1e-3)
    assert b.n_qr_fallbacks == 1
    # the same graph solved on QR from the start: the fallback is exactly that session, not an approximation
    qr = _stop(BackendConfig(factorization="QR"))
    np.testing.assert_array_equal(b.estimate(), qr.estimate())
    np.testing.assert_array_equal(b.marginal_covariance(1), qr.marginal_covariance(1))
    # the joint information is the textbook one: pose 1 is pose 0 plus the increment, its along-track sigma
    # sqrt(3^2 + 0.0005^2 + (0.05 * 0.0013)^2) m
    assert np.sqrt(b.marginal_covariance(1)[0, 0]) == pytest.approx(np.hypot(3.0, 5e-4), rel=1e-6)


def test_a_normal_step_stays_on_cholesky():
    # 0.15 m with its 1.9 mm sigma (R ratio ~1,600): no refusal, no fallback, the configured factorization
    b = _stop(step=0.15, sigma_x=0.005 * np.sqrt(0.15))
    assert b.n_qr_fallbacks == 0
    assert str(b.isam.params().getFactorization()).endswith("CHOLESKY")


@pytest.mark.parametrize("factorization", ["CHOLESKY", "QR"])
def test_a_truly_free_direction_is_still_refused(factorization):
    # three rail priors on pose 1 (4 cm across, 6 mrad): nothing fixes it along the track. Cholesky refuses it,
    # its QR retry is refused by the determinacy check, and a QR backend refuses it the same way (QR alone would
    # leave x at the initial guess)
    b = Backend(BackendConfig(factorization=factorization))
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-4)
    b.update()
    before = b.estimate()
    b.add_pose(1, [1.0, 0.0, 0.0])
    ids = [b.add_rail_prior(1, RAIL) for _ in range(3)]
    with pytest.raises(UpdateError) as err:
        b.update()
    assert err.value.cause is UpdateFailure.INDETERMINATE and err.value.factor_ids == tuple(ids)
    assert "pose 1" in str(err.value)
    assert b.n_qr_fallbacks == 0 and not b.has_pose(1)
    np.testing.assert_array_equal(b.estimate(), before)
    # the backend goes on: the same pose with an along-track tie updates
    b.add_pose(1, [1.0, 0.0, 0.0])
    b.add_rail_prior(1, RAIL)
    b.add_between(0, 1, [1.0, 0.0, 0.0], np.diag([0.01, 0.01, 0.001]))
    b.update()
    assert b.pose(1)[0] == pytest.approx(1.0)


def test_qr_refuses_a_removal_that_frees_a_pose():
    # on QR, removing the only along-track tie of pose 1 leaves it free: refused (Cholesky refuses it natively)
    b = Backend(BackendConfig(factorization="QR"))
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-4)
    b.add_pose(1, [1.0, 0.0, 0.0])
    tie = b.add_between(0, 1, [1.0, 0.0, 0.0], np.diag([0.01, 0.01, 0.001]))
    b.add_rail_prior(1, RAIL)
    b.update()
    b.remove_factors([tie])
    with pytest.raises(UpdateError) as err:
        b.update()
    assert err.value.cause is UpdateFailure.INDETERMINATE and "pose 1" in str(err.value)
    assert len(b.edges) == 3  # prior, between, rail: the removal was discarded


def _continue(b: Backend, n: int = 12) -> Backend:
    """A chain after the stop: 0.3 m steps, a rail prior each, all on the same scale segment."""
    for k in range(2, 2 + n):
        b.add_pose(k, [4166.0013 + 0.3 * (k - 1), 0.0, 0.0])
        b.add_scaled_odometry(k - 1, k, [0.3, 0.0, 0.0], np.diag([0.0027, 6.7e-3, 3.4e-3]) ** 2)
        b.add_rail_prior(k, RAIL)
        b.update()
    return b


def test_a_session_on_qr_saves_and_replays_exactly(tmp_path):
    b = _stop()
    path = b.save(tmp_path / "session.json")
    doc = json.loads(path.read_text())
    assert doc["version"] == 4 and doc["qr"] == {"active": True, "fallbacks": 1}
    loaded = Backend.load(path)
    assert loaded.n_qr_fallbacks == 1 and str(loaded.isam.params().getFactorization()).endswith("QR")
    np.testing.assert_array_equal(_continue(loaded).estimate(), _continue(b).estimate())
    doc["qr"]["active"] = "false"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(Exception, match="qr.active must be true or false"):
        Backend.load(tmp_path / "bad.json")


def test_a_restart_goes_back_to_cholesky():
    # Marginalization.RESTART rebuilds iSAM2 with the configured factorization: the fallback lasts one session
    b = _continue(_stop(BackendConfig(marginalization=Marginalization.RESTART)))
    assert str(b.isam.params().getFactorization()).endswith("QR")
    b.marginalize([0, 1])
    assert b.n_qr_fallbacks == 1 and str(b.isam.params().getFactorization()).endswith("CHOLESKY")
    last = b.indices[-1]
    b.add_pose(last + 1, [4166.0013 + 0.3 * last, 0.0, 0.0])
    b.add_scaled_odometry(last, last + 1, [0.3, 0.0, 0.0], np.diag([0.0027, 6.7e-3, 3.4e-3]) ** 2)
    b.update()
    assert b.n_qr_fallbacks == 1


def _second_stop(b: Backend) -> Backend:
    b.add_pose(2, [4166.0026, 0.0, 0.0])
    b.add_scaled_odometry(1, 2, [0.0013, 0.0, 0.0], np.diag([5e-4, 6.7e-3, 3.4e-3]) ** 2)
    b.update()
    return b


def test_a_restart_that_cholesky_refuses_falls_back_to_qr():
    # freezing pose 0 leaves the stiff pair 1-2 live with only the frozen marginal (3 m) along the track: the
    # restart's batch elimination on Cholesky is refused the same way, so it is rebuilt on QR
    b = _second_stop(_stop(BackendConfig(marginalization=Marginalization.RESTART)))
    full = _second_stop(_stop(BackendConfig(factorization="QR")))
    b.marginalize([0])
    assert b.n_qr_fallbacks == 2 and str(b.isam.params().getFactorization()).endswith("QR")
    np.testing.assert_allclose(b.estimate(), full.estimate(), atol=1e-9)
    np.testing.assert_allclose(b.marginal_covariance(2), full.marginal_covariance(2), rtol=1e-6, atol=1e-12)
    b.marginalize([1])  # one live pose: Cholesky accepts the restart again
    assert b.n_qr_fallbacks == 2 and str(b.isam.params().getFactorization()).endswith("CHOLESKY")
    assert dataclasses.asdict(b.config)["factorization"] == "CHOLESKY"


def test_a_tunnel_run_starting_at_rest_with_an_unknown_chainage_finishes():
    """The pipeline (simulated 20 m tunnel, seed 0): the run starts at rest, so its first keyframes move ~1 mm with
    the 0.5 mm floor sigma; with a 3 m along-track start sigma (a start at a chainage known to metres, what the 5 km
    run's window knows at 4.2 km) GTSAM's Cholesky refused the update of keyframe 5 and the run stopped with an
    ``UpdateError``. Now it falls back to QR and gives the accuracy of the same log started with the default 1 cm."""
    from fgslam.drivers.tunnel import radar_metrics
    from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
    from frontends.sim.tunnel import default_config, simulate_tunnel

    log = simulate_tunnel(default_config(seed=0, length=20.0)).log
    base = TunnelSlamConfig()
    loose = replay_log(log, dataclasses.replace(base, start_sigma_xyt=(3.0, 0.01, 0.002)))
    known = replay_log(log, base)
    assert loose.backend.n_qr_fallbacks == 1 and known.backend.n_qr_fallbacks == 0
    m_loose, m_known = (radar_metrics(r.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
                        for r in (loose, known))
    assert m_known["rmse_y"] < 0.03 and m_known["error_x"] < 0.2  # the default run itself is sound (0.016 / 0.057)
    assert abs(m_loose["error_x"] - m_known["error_x"]) < 1e-3 and abs(m_loose["rmse_y"] - m_known["rmse_y"]) < 1e-3
