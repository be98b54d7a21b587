"""The encoder slip gate without Doppler (``odometry.slip.match_window_x``): the keyframe matched in a widened
window against its submap; a match far ahead of the encoder's prediction (a chi-square gate with the match's own
covariance) flags the step as a slip. Simulated stop-and-go scene, the Doppler column removed."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam.drivers.tunnel import radar_metrics
from fgslam.errors import ConfigError
from fgslam.slam.tunnel import SlipGateConfig, TunnelSlamConfig, replay_log
from frontends.sim.tunnel import family_config, simulate_tunnel


def _config(window: float) -> TunnelSlamConfig:
    cfg = TunnelSlamConfig()
    return replace(cfg, odometry=replace(cfg.odometry, slip=replace(cfg.odometry.slip, match_window_x=window)))


@pytest.fixture(scope="module")
def no_doppler_stopgo():
    """Held-out stopgo seed 5995 (never used to choose a setting), 30 m, its Doppler column removed (a radar
    without Doppler): the Doppler slip gate has nothing to compare with."""
    sim = simulate_tunnel(family_config("stopgo", 5995, length=30.0))
    log = replace(sim.log, doppler=np.full(sim.log.n_detections, np.nan))
    return sim, log


def _slip_steps(sim, log, spf: int) -> np.ndarray:
    """Ground truth (scoring only): keys ending the keyframe steps in which the encoder lost more than 1 cm."""
    enc = sim.config.encoder
    gt = log.groundtruth
    s_true = log.rail.locate(gt.positions_xy)[2]
    if enc.time_offset_s:
        s_true = np.interp(gt.stamps - enc.time_offset_s, gt.stamps, s_true)
    s_meas = log.rail.locate(log.odometry.positions_xy)[2]
    keys = np.arange(0, log.n_scans, spf)
    lost = (1.0 + enc.scale_error) * np.diff(s_true[keys]) - np.diff(s_meas[keys])
    return keys[1:][lost > 0.01]


@pytest.mark.slow
def test_match_gate_flags_slips_without_doppler_and_lowers_error_x(no_doppler_stopgo):
    sim, log = no_doppler_stopgo
    off = replay_log(log, _config(0.0))
    on = replay_log(log, _config(1.0))
    assert len(off.slip_keys) == 0  # without Doppler the default gate never flags
    slips = _slip_steps(sim, log, TunnelSlamConfig().scans_per_frame)
    assert len(slips) > 0
    assert len(on.slip_keys) >= 1
    assert np.isin(on.slip_keys, slips).all()  # every flagged step is a true slip step
    x_off = radar_metrics(off.trajectory, log.groundtruth, rail=log.rail)["error_x"]
    x_on = radar_metrics(on.trajectory, log.groundtruth, rail=log.rail)["error_x"]
    assert x_on < 0.5 * x_off


@pytest.mark.parametrize("field, value", [("match_window_x", -0.5), ("match_window_x", float("nan")),
                                          ("match_gate_sigmas", 0.0), ("match_gate_sigmas", float("inf"))])
def test_bad_match_gate_settings_are_config_errors(field, value):
    with pytest.raises(ConfigError, match=f"odometry.slip.{field}"):
        SlipGateConfig(**{field: value})
