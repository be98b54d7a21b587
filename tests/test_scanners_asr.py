"""ASR front-end (seed paper 002, eq. 5): the ratio, its calibrated inversion and the ASR ≈ 0 fallback."""

import numpy as np
import pytest

from fgslam.errors import InputError
from fgslam.io.hallwaylog import RIG_ASR, HallwayScene, ScannerMeta
from frontends.scanners.asr import AsrCalibration, AsrConfig, AsrMode, asr_points, asr_value
from frontends.scanners.cycles import cycle_table
from frontends.scanners.radar import BeamPattern, FmcwRadarModel
from frontends.sim.hallway import HallwaySimConfig, simulate_scene_log


def test_asr_value_is_eq5():
    p1, p2 = 3.0, 1.0
    assert asr_value(10 * np.log10(p1), 10 * np.log10(p2)) == pytest.approx((p1 - p2) / (p1 + p2))
    assert asr_value(5.0, 5.0) == 0.0


def test_calibration_inverts_the_nominal_pattern():
    beam = BeamPattern(40.0)
    cal = AsrCalibration.from_beam(beam, 30.0, 15.0)
    th = np.radians(np.linspace(-14, 14, 29))
    a = asr_value(2 * beam.gain_db(th - np.radians(15)), 2 * beam.gain_db(th + np.radians(15)))
    est, inside = cal.angle(a)
    assert inside.all() and np.allclose(est, th, atol=1e-4)
    with pytest.raises(InputError):
        AsrCalibration(np.array([0.0, 1.0]), np.array([0.5, 0.1]))


def _single_reflector_log(xy, boresight_error=0.0, mismatch=0.0, seed=5):
    tg = np.array([[xy[0], xy[1], 0.0]])
    scene = HallwayScene("reflector", np.zeros((0, 4)), (), (), tg, ("ref",), np.array([5.0]), ("swerling0",), {})
    cfg = HallwaySimConfig(scene="office", seed=seed, scanner=ScannerMeta(scans_per_pose=1),
                           asr_boresight_error_deg=boresight_error, asr_gain_mismatch_db=mismatch)
    return simulate_scene_log(scene, np.zeros((1, 3)), cfg)


def test_asr_zero_fallback_puts_points_on_the_reflector_bearing():
    xy = np.array([3.0, 1.2])
    log = _single_reflector_log(xy)
    pts = asr_points(cycle_table(log, RIG_ASR), None, AsrConfig(AsrMode.ZERO, zero_threshold=0.1))
    assert len(pts.range) >= 1
    bearing = np.arctan2(pts.points_xy[:, 1], pts.points_xy[:, 0])
    assert np.all(np.abs(bearing - np.arctan2(xy[1], xy[0])) < np.radians(2.0))
    assert np.all(np.abs(pts.range - np.hypot(*xy)) < 0.1)


def test_calibrated_asr_angle_error_small_without_tolerances_and_biased_with_them():
    xy = np.array([3.0, -0.8])
    model = FmcwRadarModel()
    cal = AsrCalibration.from_beam(model.beam, 30.0, 15.0)
    errs = []
    for bore_err in (0.0, 2.0):
        log = _single_reflector_log(xy, boresight_error=bore_err)
        pts = asr_points(cycle_table(log, RIG_ASR), cal, AsrConfig(AsrMode.CALIBRATED))
        assert len(pts.range) > 20
        errs.append(np.mean(np.hypot(*(pts.points_xy - xy).T)))
    assert errs[0] < 0.06  # noise only
    assert errs[1] > errs[0]  # an unknown boresight error of sensor 1 biases the angle


def test_calibrated_mode_needs_a_table():
    log = _single_reflector_log((3.0, 0.0))
    with pytest.raises(InputError, match="calibration"):
        asr_points(cycle_table(log, RIG_ASR), None, AsrConfig(AsrMode.CALIBRATED))
