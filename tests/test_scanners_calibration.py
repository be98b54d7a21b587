"""ASR self-calibration (issue 17): sensor 1's boresight error and gain mismatch learnt from the data, the nominal
fallback when the data do not support it, and the learnt table beating the nominal one (simulated seeds)."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError
from fgslam.io.hallwaylog import RIG_ASR, HallwayScene, ScannerMeta
from frontends.scanners.asr import (
    AsrCalibration,
    AsrConfig,
    AsrMode,
    AsrSelfCalibrationConfig,
    asr_pairs,
    calibration_samples,
    estimate_asr_calibration,
    pairs_to_points,
)
from frontends.scanners.cycles import cycle_table, cycle_table_from_arrays
from frontends.scanners.radar import FmcwRadarModel
from frontends.sim.hallway import HallwaySimConfig, simulate_scene_log

CFG = AsrSelfCalibrationConfig()


def _reflector_log(seed, bore, gain, n_targets=6, scans=8):
    """Point targets of 10 dBsm (Swerling 1: the RCS changes per revolution) 60° apart around one pose, ranges
    0.7 m apart (3-6.5 m, shuffled by the seed) so that neighbours seen together stay resolved in range (0.6 m).
    On point targets the boresight estimate carries the parallax of the 4 cm pair, ``2 atan(0.02 / r)`` (0.35-0.76°
    here; see ``calibration_samples``)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)[:n_targets] + rng.uniform(0, 0.5)
    r = rng.permutation(np.arange(3.0, 6.51, 0.7))[:n_targets]
    tg = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.zeros(n_targets)])
    scene = HallwayScene("reflectors", np.zeros((0, 4)), (), (), tg, tuple(f"r{i}" for i in range(n_targets)),
                         np.full(n_targets, 10.0), ("swerling1",) * n_targets, {})
    cfg = HallwaySimConfig(scene="office", seed=seed, scanner=ScannerMeta(scans_per_pose=scans),
                           asr_boresight_error_deg=bore, asr_gain_mismatch_db=gain)
    return simulate_scene_log(scene, np.zeros((1, 3)), cfg), tg


def _samples(log):
    sc1 = dataclasses.replace(log.scanner, scans_per_pose=1)
    c = log.columns
    gains, seps = [], []
    for s in range(log.scanner.scans_per_pose):
        m = (c["rig"] == RIG_ASR) & (c["scan"] == s)
        z = np.zeros(int(m.sum()), np.int64)
        tab = cycle_table_from_arrays(z, z, c["step"][m], c["sensor"][m], c["range"][m], c["power_db"][m],
                                      np.nonzero(m)[0], 1, sc1)
        out = calibration_samples(tab, asr_pairs(tab, 0.15), CFG)
        gains.append(out["gain_db"])
        seps.append(out["peak_separation_deg"])
    return np.concatenate(gains), np.concatenate(seps)


@pytest.mark.parametrize("seed,bore,gain", [(1, 2.0, -1.0), (2, -1.5, 1.5), (3, 0.0, 0.0)])
def test_learns_boresight_and_gain_of_sensor_1(seed, bore, gain):
    log, tg = _reflector_log(seed, bore, gain)
    g, sep = _samples(log)
    model = FmcwRadarModel()
    est = estimate_asr_calibration(g, sep, model.beam, log.scanner.asr_offset_deg, 15.0, CFG)
    assert est.boresight_used and est.gain_used, est.reason
    parallax = np.degrees(2 * np.arctan(0.5 * log.scanner.asr_separation / np.mean(np.hypot(tg[:, 0], tg[:, 1]))))
    assert est.boresight_error_deg == pytest.approx(bore - parallax, abs=0.2 + 3 * est.se_boresight_deg)
    assert est.gain_mismatch_db == pytest.approx(gain, abs=max(0.3, 3 * est.se_gain_db))


def test_learnt_table_places_points_better_than_the_nominal_one():
    """The baseline the learnt calibration claims to beat: the nominal (datasheet) table; several seeds."""
    model = FmcwRadarModel()
    for seed in (4, 5, 6):
        log, tg = _reflector_log(seed, 2.5, -1.5)
        g, sep = _samples(log)
        est = estimate_asr_calibration(g, sep, model.beam, log.scanner.asr_offset_deg, 15.0, CFG)
        table = cycle_table(log, RIG_ASR)
        pairs = asr_pairs(table, 0.15)
        errs = []
        for cal in (AsrCalibration.from_beam(model.beam, 30.0, 15.0), est.calibration):
            pts = pairs_to_points(pairs, cal, AsrConfig(AsrMode.CALIBRATED))
            d = np.min(np.hypot(pts.points_xy[:, None, 0] - tg[None, :, 0], pts.points_xy[:, None, 1] - tg[None, :, 1]), axis=1)
            errs.append(np.median(d))
        assert errs[1] < errs[0], (seed, errs, est.to_mapping())


def test_falls_back_to_the_nominal_pair_without_enough_data():
    log, _ = _reflector_log(7, 2.0, -1.0, n_targets=1, scans=1)
    g, sep = _samples(log)
    model = FmcwRadarModel()
    est = estimate_asr_calibration(g, sep, model.beam, 30.0, 15.0, CFG)
    assert not est.boresight_used and not est.gain_used
    assert "nominal" in est.reason and "<" in est.reason
    nominal = AsrCalibration.from_beam(model.beam, 30.0, 15.0)
    assert np.array_equal(est.calibration.asr, nominal.asr)
    off = estimate_asr_calibration(np.zeros(100), np.full(100, -30.0), model.beam, 30.0, 15.0,
                                   AsrSelfCalibrationConfig(enabled=False))
    assert not off.boresight_used and "disabled" in off.reason


def test_calibration_table_with_errors_inverts_the_erroneous_pair():
    model = FmcwRadarModel()
    cal = AsrCalibration.from_beam(model.beam, 30.0, 15.0, boresight_error_deg=2.0, gain_mismatch_db=-1.0)
    th = np.radians(np.linspace(-12, 12, 25))
    h, e = np.radians(15.0), np.radians(2.0)
    from frontends.scanners.asr import asr_value

    a = asr_value(2 * model.beam.gain_db(th - h), 2 * model.beam.gain_db(th + h - e) - 1.0)
    est, inside = cal.angle(a)
    assert inside.all() and np.allclose(est, th, atol=1e-4)


def test_bad_self_calibration_config_is_config_error():
    with pytest.raises(ConfigError, match="self-calibration"):
        AsrSelfCalibrationConfig(min_track_steps=2)
    with pytest.raises(ConfigError, match="self-calibration"):
        AsrSelfCalibrationConfig(track_gate=0.0)
