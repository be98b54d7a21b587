"""Occluder filter of the scanner maps (issue 17, branch hall): points behind a surface that other rays end on are
dropped (double reflections), points behind a cell that rays pass through are kept (lamps, misplaced returns);
the F1 gain on a small held-out scene against main's mapping (filter off); bad inputs; the SLAM matcher settings."""

import dataclasses

import numpy as np
import pytest

from fgslam.drivers.hallway import HallwayRunConfig, run_hallway_log
from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.slam.scanners import ScannerMapConfig, ScannerSlamConfig, occluder_mask
from frontends.sim.hallway import simulate_family_log

SPEC = GridSpec(-1.0, -5.0, 0.1, 100, 100)  # x -1..9, y -5..5


def _wall_and_ghost(lamp_passes: int = 0):
    """A wall at x = 2 hit head-on by 5 rays from each of 3 poses, a ghost at x = 4 behind it (its ray crosses
    the wall at y = 0.05), and optionally ``lamp_passes`` rays through the wall cell to a far wall at x = 8."""
    origins, points = [], []
    for oy in (-1.0, 0.0, 1.0):
        for k in range(5):
            origins.append((0.0, oy))
            points.append((2.05, 0.05 + 0.01 * k))
    origins.append((0.0, 0.05))
    points.append((4.0, 0.05))  # the ghost
    for k in range(lamp_passes):
        origins.append((0.0, 0.05))
        points.append((8.0, 0.05 + 0.001 * k))
    return np.array(origins), np.array(points)


def test_a_point_behind_a_wall_other_rays_end_on_is_dropped_and_the_wall_kept():
    o, p = _wall_and_ghost()
    keep = occluder_mask(SPEC, o, p, ScannerMapConfig())
    assert keep[:15].all()  # the wall points themselves
    assert not keep[15]  # the ghost behind it


def test_a_cell_that_rays_pass_through_does_not_occlude():
    # 15 hits in the wall cell (5 of them in the very cell the rays cross), 20 rays through it: seen through
    o, p = _wall_and_ghost(lamp_passes=20)
    keep = occluder_mask(SPEC, o, p, ScannerMapConfig())
    assert keep.all()
    # with a ratio low enough to call it solid again, the ghost and the far points go
    keep = occluder_mask(SPEC, o, p, ScannerMapConfig(occluder_ratio=0.1))
    assert not keep[15:].any() and keep[:15].all()


def test_a_single_hit_never_occludes():
    o = np.array([[0.0, 0.05], [0.0, 0.05]])
    p = np.array([[2.05, 0.05], [4.0, 0.05]])
    assert occluder_mask(SPEC, o, p, ScannerMapConfig()).all()  # min_hits 2
    assert not occluder_mask(SPEC, o, p, ScannerMapConfig(occluder_min_hits=1))[1]


def test_occluder_bad_inputs():
    with pytest.raises(InputError, match="2 origins for 3 points"):
        occluder_mask(SPEC, np.zeros((2, 2)), np.ones((3, 2)), ScannerMapConfig())
    with pytest.raises(InputError, match="finite"):
        occluder_mask(SPEC, np.zeros((1, 2)), np.array([[np.nan, 1.0]]), ScannerMapConfig())
    assert occluder_mask(SPEC, np.zeros((0, 2)), np.zeros((0, 2)), ScannerMapConfig()).shape == (0,)
    for bad in ({"occluder_ratio": 0.0}, {"occluder_min_hits": 0}, {"occluder_margin": -0.1}, {"occluder_start": -1.0},
                {"occluder_auto_share": 0.0}, {"occluder_auto_share": 1.5}):
        with pytest.raises(ConfigError, match="occluder"):
            ScannerMapConfig(**bad)


def test_occluder_filter_raises_f1_on_a_small_held_out_hallway_against_mains_mapping():
    """Held-out family (never tuned on), simulated seed 101, 5 poses, 1 revolution each. main's mapping = the
    filter off. Measured when written: lateration 0.408 -> 0.453, ASR≈0 0.402 -> 0.425, calibrated ASR unchanged
    (its filter is off by default)."""
    log = simulate_family_log("hallway_1.5m_studs_frames", 101, max_poses=5, scans_per_pose=1)
    cfg = HallwayRunConfig()
    cfg = dataclasses.replace(cfg, slam=dataclasses.replace(cfg.slam, enabled=False))
    off = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, occluder_lateration=False, occluder_asr=False))
    after, before = run_hallway_log(log, cfg).metrics, run_hallway_log(log, off).metrics
    assert after["lateration"]["f1"] >= before["lateration"]["f1"] + 0.03
    assert after["lateration"]["precision"] > before["lateration"]["precision"]
    assert after["asr"]["f1"] > before["asr"]["f1"]
    assert after["asr_calibrated"]["f1"] == pytest.approx(before["asr_calibrated"]["f1"])
    # the filter only removes points: every map's occupied cells are a subset in count
    assert after["lateration"]["occupied_cells"] < before["lateration"]["occupied_cells"]


def test_calibrated_asr_occluder_follows_the_asr_zero_multipath_share(scanner_on_true_poses):
    """The automatic switch (map.occluder_auto_share): the calibrated-ASR map equals the forced-on map when the
    ASR≈0 occluder share reaches the threshold and the never-on map otherwise (simulated held-out seed 101, 5 poses)."""
    from fgslam.slam.scanners import Technique

    slam, _, known, spec = scanner_on_true_poses("hallway_1.5m_studs_frames", 101, 5)
    cfg = slam.config
    share = slam.multipath_share(known, spec)
    assert 0.0 < share < 1.0
    grids = {}
    for name, over in (("auto", {}), ("on", {"occluder_asr_calibrated": True}), ("never", {"occluder_auto_share": 1.0}),
                       ("low", {"occluder_auto_share": share / 2})):
        slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, **over))
        grids[name] = slam.map(Technique.ASR_CALIBRATED, known, spec)[1].logodds
    assert not np.array_equal(grids["on"], grids["never"])
    assert np.array_equal(grids["low"], grids["on"])
    assert np.array_equal(grids["auto"], grids["on" if share >= cfg.map.occluder_auto_share else "never"])


def test_matcher_settings_reach_the_matcher():
    from fgslam.io.hallwaylog import ScannerMeta
    from fgslam.slam.scanners import ScannerConfig, ScannerSlam
    from frontends.scanners.radar import FmcwRadarModel

    slam = ScannerSlam(ScannerConfig(slam=ScannerSlamConfig(temperature=3.0, matcher_self_calibrate=False)),
                       FmcwRadarModel(), ScannerMeta())
    assert slam._matcher.config.temperature == 3.0 and not slam._matcher.config.self_calibrate
    default = ScannerSlamConfig()
    assert default.temperature == 20.0 and default.matcher_self_calibrate  # T = 5 without it: tried, not kept
