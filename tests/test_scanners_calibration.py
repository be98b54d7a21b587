"""ASR self-calibration (issue 17): sensor 1's boresight error and gain mismatch learnt from the data, the nominal
fallback when the data do not support it, and the learnt table beating the nominal one (simulated seeds)."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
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
    parallax_deg,
)
from frontends.scanners.cycles import cycle_table, cycle_table_from_arrays
from frontends.scanners.radar import FmcwRadarModel
from frontends.sim.hallway import HallwaySimConfig, simulate_scene_log

CFG = AsrSelfCalibrationConfig()


def _reflector_log(seed, bore, gain, n_targets=6, scans=8):
    """Point targets of 10 dBsm (Swerling 1: the RCS changes per revolution) 60° apart around one pose, ranges
    0.7 m apart (3-6.5 m, shuffled by the seed) so that neighbours seen together stay resolved in range (0.6 m).
    On point targets the boresight samples carry the full parallax of the 4 cm pair (0.34-0.74° here; see
    ``parallax_deg``)."""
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
    gains, seps, ranges = [], [], []
    for s in range(log.scanner.scans_per_pose):
        m = (c["rig"] == RIG_ASR) & (c["scan"] == s)
        z = np.zeros(int(m.sum()), np.int64)
        tab = cycle_table_from_arrays(z, z, c["step"][m], c["sensor"][m], c["range"][m], c["power_db"][m],
                                      np.nonzero(m)[0], 1, sc1)
        out = calibration_samples(tab, asr_pairs(tab, 0.15), CFG)
        gains.append(out["gain_db"])
        seps.append(out["peak_separation_deg"])
        ranges.append(out["separation_range_m"])
    return np.concatenate(gains), np.concatenate(seps), np.concatenate(ranges)


@pytest.mark.parametrize("seed,bore,gain", [(1, 2.0, -1.0), (2, -1.5, 1.5), (3, 0.0, 0.0)])
def test_learns_boresight_and_gain_of_sensor_1(seed, bore, gain):
    """Point targets only: with the full parallax model (fraction 1) the boresight is unbiased; without it
    (fraction 0) it is low by the point-target parallax at the targets' ranges."""
    log, tg = _reflector_log(seed, bore, gain)
    g, sep, rr = _samples(log)
    model = FmcwRadarModel()
    s = log.scanner.asr_separation
    full = dataclasses.replace(CFG, parallax_fraction=1.0)
    est = estimate_asr_calibration(g, sep, model.beam, log.scanner.asr_offset_deg, 15.0, full, rr, s)
    assert est.boresight_used and est.gain_used, est.reason
    assert est.boresight_error_deg == pytest.approx(bore, abs=0.15 + 3 * est.se_boresight_deg)
    assert est.gain_mismatch_db == pytest.approx(gain, abs=max(0.3, 3 * est.se_gain_db))
    raw = estimate_asr_calibration(g, sep, model.beam, log.scanner.asr_offset_deg, 15.0,
                                   dataclasses.replace(CFG, parallax_fraction=0.0), rr, s)
    parallax = float(np.median(parallax_deg(np.hypot(tg[:, 0], tg[:, 1]), s, log.scanner.asr_offset_deg)))
    assert raw.boresight_error_deg == pytest.approx(bore - parallax, abs=0.15 + 3 * raw.se_boresight_deg)


def test_parallax_matches_the_pair_geometry():
    """For a point target at (r, 0), the platform angle at which each ASR sensor's boresight points at it, found
    numerically from the rig geometry (``sensor_geometry``): the two differ by ``offset - parallax``, so a
    boresight sample ``offset + (peak0 - peak1)`` of a perfect pair reads ``-parallax_deg(r)``."""
    from frontends.scanners.rig import sensor_geometry

    sc = ScannerMeta()
    betas = np.radians(np.linspace(-60, 60, 1_200_001))
    for r in (0.5, 1.0, 2.0, 5.0):
        peak = []
        for sensor in (0, 1):
            xy, bore = sensor_geometry(np.zeros(3), betas, RIG_ASR, sensor, sc)
            miss = (np.arctan2(-xy[:, 1], r - xy[:, 0]) - bore + np.pi) % (2 * np.pi) - np.pi
            peak.append(betas[np.argmin(np.abs(miss))])
        sample = sc.asr_offset_deg + np.degrees(peak[0] - peak[1])
        assert sample == pytest.approx(-parallax_deg(np.array([r]), sc.asr_separation, sc.asr_offset_deg)[0], abs=2e-4)


def test_parallax_bad_inputs():
    with pytest.raises(InputError, match="ranges"):
        parallax_deg(np.array([1.0, 0.0]), 0.04, 30.0)
    with pytest.raises(InputError, match="separation"):
        parallax_deg(np.array([1.0]), -0.04, 30.0)
    beam = FmcwRadarModel().beam
    with pytest.raises(InputError, match="range of every"):
        estimate_asr_calibration(np.zeros(20), np.zeros(20), beam, 30.0, 15.0, CFG, None, 0.04)
    with pytest.raises(InputError, match="19 separation ranges for 20"):
        estimate_asr_calibration(np.zeros(20), np.zeros(20), beam, 30.0, 15.0, CFG, np.ones(19), 0.04)
    with pytest.raises(ConfigError, match="parallax_fraction"):
        AsrSelfCalibrationConfig(parallax_fraction=-0.1)


def test_learnt_table_places_points_better_than_the_nominal_one():
    """The baseline the learnt calibration claims to beat: the nominal (datasheet) table; several seeds."""
    model = FmcwRadarModel()
    for seed in (4, 5, 6):
        log, tg = _reflector_log(seed, 2.5, -1.5)
        g, sep, rr = _samples(log)
        est = estimate_asr_calibration(g, sep, model.beam, log.scanner.asr_offset_deg, 15.0, CFG, rr,
                                       log.scanner.asr_separation)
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
    g, sep, rr = _samples(log)
    model = FmcwRadarModel()
    est = estimate_asr_calibration(g, sep, model.beam, 30.0, 15.0, CFG, rr, log.scanner.asr_separation)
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


@pytest.mark.slow
@pytest.mark.parametrize("name,seed", [("hallway_1.5m_studs_frames", 101), ("hallway_3m_concrete_glass", 102),
                                       ("lobby_14x10_pillars_glass", 101)])
def test_boresight_within_half_a_degree_on_held_out_families(name, seed):
    """Held-out families (6 poses, simulated; the parallax fraction 0.5 was chosen on the tuned-on families): the
    learnt boresight of sensor 1 is within 0.5 deg of the simulator's true error, and closer to it than without
    the parallax model (which reads 0.5-1 deg low)."""
    from fgslam.drivers.hallway import revolutions
    from fgslam.slam.scanners import ScannerConfig, ScannerSlam, ScannerSlamConfig
    from frontends.sim.hallway import simulate_family_log

    log = simulate_family_log(name, seed, max_poses=6)
    true = log.meta_extra["simulated"]["config"]["asr_boresight_error_deg"]
    est = {}
    for k in (0.5, 0.0):
        cfg = ScannerConfig(slam=ScannerSlamConfig(enabled=False), asr_calibration=dataclasses.replace(CFG, parallax_fraction=k))
        slam = ScannerSlam(cfg, FmcwRadarModel.from_mapping(log.sensor), log.scanner)
        for rev, _, gt in revolutions(log):
            slam.add_revolution(rev, known_xyt=gt)
        slam.finish()
        est[k] = slam.calibration_estimate()
    assert est[0.5].boresight_used, est[0.5].reason
    assert abs(est[0.5].boresight_error_deg - true) <= 0.5, (est[0.5].to_mapping(), true)
    assert abs(est[0.5].boresight_error_deg - true) < abs(est[0.0].boresight_error_deg - true)


def test_parallax_angles_invert_the_asr_of_a_displaced_pair():
    """ASR of a point target at (r, theta) from the rig geometry (sensors 4 cm apart, sensor 1 with a boresight
    error and gain mismatch): the range-dependent inversion (fraction 1, point targets) recovers theta to
    0.05 deg; the single co-located table is farther off."""
    from frontends.scanners.asr import asr_value, parallax_angles

    beam = FmcwRadarModel().beam
    sc = ScannerMeta()
    h, e, gain = np.radians(sc.asr_offset_deg) / 2, 1.2, -0.8
    r = np.repeat([0.8, 1.5, 3.0], 5)
    th = np.tile(np.radians([-10.0, -5.0, 0.0, 5.0, 10.0]), 3)
    d = sc.asr_separation / 2
    a0 = np.arctan2(r * np.sin(th) - d, r * np.cos(th)) - h  # off sensor 0's boresight (sensor 0 on the left)
    a1 = np.arctan2(r * np.sin(th) + d, r * np.cos(th)) + h - np.radians(e)
    asr = asr_value(2 * beam.gain_db(a0), 2 * beam.gain_db(a1) + gain)
    ang, inside = parallax_angles(asr, r, beam, sc.asr_offset_deg, 15.0, e, gain, sc.asr_separation, 1.0, step_deg=0.005)
    assert inside.all()
    assert np.max(np.abs(np.degrees(ang - th))) < 0.05
    single, _ = AsrCalibration.from_beam(beam, sc.asr_offset_deg, 15.0, boresight_error_deg=e, gain_mismatch_db=gain).angle(asr)
    assert np.max(np.abs(np.degrees(single - th))) > 2 * np.max(np.abs(np.degrees(ang - th)))
    with pytest.raises(InputError, match="3 ranges for 15"):
        parallax_angles(asr, r[:3], beam, sc.asr_offset_deg, 15.0, e, gain, sc.asr_separation, 1.0)


def test_gain_is_used_only_together_with_the_boresight_by_default():
    """Enough gain samples (tight) but too few boresight samples: the nominal pair stays whole unless
    gain_needs_boresight is off; with both supported both are used."""
    model = FmcwRadarModel()
    rng = np.random.default_rng(3)
    gain = 1.2 + 0.05 * rng.standard_normal(40)
    few_sep = -30.0 + 0.1 * rng.standard_normal(5)  # 5 < min_samples
    est = estimate_asr_calibration(gain, few_sep, model.beam, 30.0, 15.0, AsrSelfCalibrationConfig())
    assert not est.boresight_used and not est.gain_used and "gain_needs_boresight" in est.reason
    assert np.array_equal(est.calibration.asr, AsrCalibration.from_beam(model.beam, 30.0, 15.0).asr)
    alone = estimate_asr_calibration(gain, few_sep, model.beam, 30.0, 15.0,
                                     AsrSelfCalibrationConfig(gain_needs_boresight=False))
    assert alone.gain_used and not alone.boresight_used and alone.gain_mismatch_db == pytest.approx(1.2, abs=0.05)
    both = estimate_asr_calibration(gain, -30.0 + 0.1 * rng.standard_normal(40), model.beam, 30.0, 15.0,
                                    AsrSelfCalibrationConfig())
    assert both.gain_used and both.boresight_used
