"""The encoder slip gate of the tunnel radar SLAM (``OdometryConfig.slip``, :class:`SlipGateConfig`).

A short simulated tunnel (default scene, seed 11, 12 m) whose encoder slips twice (3 s reading 30-50 % of the
motion): the encoder-trusting former default (gate off) follows the slipping wheel, the gate (scaled encoder against the Doppler
ego-velocity, label-free) flags the slip steps, hands their along-track motion to the Doppler and ends much closer
to the truth. The ground truth of the slips (what the encoder lost per keyframe step) only scores the flags.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from fgslam.config import from_dict
from fgslam.drivers.tunnel import radar_metrics, run_log, write_radar_outputs
from fgslam.errors import ConfigError
from fgslam.slam.tunnel import OdometryConfig, SlipGateConfig, TunnelSlamConfig
from frontends.sim.tunnel import default_config, simulate_tunnel

SPF = TunnelSlamConfig().scans_per_frame


@pytest.fixture(scope="module")
def sim():
    cfg = default_config(seed=11, length=12.0)
    cfg = replace(cfg, encoder=replace(cfg.encoder, slip_episodes=2, slip_duration_s=3.0, slip_min=0.3,
                                       slip_max=0.5))
    return simulate_tunnel(cfg)


def _lost_per_step(sim) -> np.ndarray:
    """Ground truth: metres the encoder lost in each keyframe step (an encoder without slip minus the encoder)."""
    log, enc = sim.log, sim.config.encoder
    s_true = log.rail.locate(log.groundtruth.positions_xy)[2]  # arc length (the sway is not encoder motion)
    s_meas = log.rail.locate(log.odometry.positions_xy)[2]
    keys = np.arange(0, log.n_scans, SPF)
    return (1.0 + enc.scale_error) * np.diff(s_true[keys]) - np.diff(s_meas[keys])


def _with_gate(**kwargs) -> TunnelSlamConfig:
    base = TunnelSlamConfig()
    return replace(base, odometry=replace(base.odometry, slip=SlipGateConfig(enabled=True, **kwargs)))


def _without_gate() -> TunnelSlamConfig:
    base = TunnelSlamConfig()
    return replace(base, odometry=replace(base.odometry, slip=SlipGateConfig(enabled=False)))


def test_the_gate_is_on_by_default() -> None:
    assert TunnelSlamConfig().odometry.slip == SlipGateConfig(enabled=True)


def test_the_gate_beats_the_encoder_trusting_default_on_a_slipping_encoder(sim) -> None:
    log = sim.log
    lost = _lost_per_step(sim)
    assert lost.sum() > 0.5  # the slips lose more than half a metre: the default cannot hide them
    plain = run_log(log, _without_gate())
    gated = run_log(log, TunnelSlamConfig())  # the default: the gate on
    e_plain = radar_metrics(plain.trajectory, log.groundtruth, rail=log.rail)["error_x"]
    e_gated = radar_metrics(gated.trajectory, log.groundtruth, rail=log.rail)["error_x"]
    assert len(plain.slip_keys) == 0
    assert e_plain > 0.3  # the default follows the slipping wheel
    assert e_gated < 0.5 * e_plain and e_gated < 0.2  # measured 0.56 -> 0.11 m
    # the flags are the slip steps: most of the lost distance is in flagged steps, few flags outside slips
    flagged = np.zeros(len(lost), dtype=bool)
    flagged[gated.slip_keys // SPF - 1] = True
    assert lost[flagged].sum() > 0.8 * lost[lost > 0].sum()
    assert np.mean(lost[flagged] > 0.01) > 0.8
    # lateral and heading are not what the gate touches
    m_plain = radar_metrics(plain.trajectory, log.groundtruth, rail=log.rail)
    m_gated = radar_metrics(gated.trajectory, log.groundtruth, rail=log.rail)
    assert m_gated["rmse_y"] < 1.5 * m_plain["rmse_y"] + 0.005


def test_report_json_lists_the_flagged_steps(sim, tmp_path) -> None:
    result = run_log(sim.log, TunnelSlamConfig())
    write_radar_outputs(tmp_path / "out", sim.log, result, TunnelSlamConfig())
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["counts"]["slip_steps"] == len(result.slip_keys) > 0
    assert report["slip_keys"] == result.slip_keys.tolist()


def test_on_the_same_tunnel_without_slips_the_gate_flags_nothing() -> None:
    cfg = default_config(seed=11, length=12.0)
    assert cfg.encoder.slip_episodes == 0
    log = simulate_tunnel(cfg).log
    plain = run_log(log, _without_gate())
    gated = run_log(log, _with_gate())
    assert len(gated.slip_keys) == 0
    np.testing.assert_array_equal(gated.trajectory.poses_xyt, plain.trajectory.poses_xyt)


def test_without_a_doppler_column_the_gate_changes_nothing(sim) -> None:
    # a log without Doppler (the column all NaN, as a log read without one): no step can be tested
    no_doppler = replace(sim.log, doppler=np.full(len(sim.log.doppler), np.nan))
    plain = run_log(no_doppler, _without_gate())
    gated = run_log(no_doppler, _with_gate())
    assert len(gated.slip_keys) == 0
    np.testing.assert_array_equal(gated.trajectory.poses_xyt, plain.trajectory.poses_xyt)


def test_without_odometry_the_gate_changes_nothing(sim) -> None:
    # radar + rail only: there is no encoder to gate (and no Doppler fit is made for the gate)
    base = replace(_without_gate(), use_odometry=False)
    plain = run_log(sim.log, base)
    gated = run_log(sim.log, replace(base, odometry=replace(base.odometry, slip=SlipGateConfig(enabled=True))))
    assert len(gated.slip_keys) == 0
    np.testing.assert_array_equal(gated.trajectory.poses_xyt, plain.trajectory.poses_xyt)


@pytest.mark.parametrize("field, value", [
    ("gate_sigmas", 0.0), ("gate_sigmas", -3.0), ("gate_sigmas", float("nan")), ("gate_sigmas", float("inf")),
    ("relative_sigma", -0.01), ("relative_sigma", float("nan")), ("slip_sigma_x", 0.0),
    ("slip_sigma_x", float("inf")), ("gate_sigmas", True), ("enabled", "yes"), ("enabled", 1),
])
def test_bad_gate_values_are_one_config_error_naming_the_field(field, value) -> None:
    with pytest.raises(ConfigError, match=f"slip.{field}"):
        SlipGateConfig(**{field: value})


def test_the_gate_reads_from_a_config_dict_and_refuses_bad_values_there() -> None:
    cfg = from_dict(TunnelSlamConfig, {"odometry": {"slip": {"enabled": True, "gate_sigmas": 5}}}, "c.yaml")
    assert cfg.odometry.slip == SlipGateConfig(enabled=True, gate_sigmas=5)
    assert isinstance(cfg.odometry, OdometryConfig)
    for bad in ({"gate_sigmas": -1}, {"slip_sigma_x": 0}, {"relative_sigma": -0.5}, {"no_such_field": 1}):
        with pytest.raises(ConfigError) as err:
            from_dict(TunnelSlamConfig, {"odometry": {"slip": bad}}, "c.yaml")
        assert "\n" not in str(err.value)
