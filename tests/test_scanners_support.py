"""Support occluder of the calibrated-ASR map (issue 17, branch ghost): a point behind a cell that the poses seeing it
outnumber the poses seeing through it is dropped (double reflections behind a wall); a point behind a cell that
other poses see through is kept (lamp arcs, misplaced returns); the automatic switch; bad inputs."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.slam.scanners import ScannerMapConfig, support_occluder_mask

SPEC = GridSpec(-1.0, -5.0, 0.1, 100, 100)  # x -1..9, y -5..5
CFG = ScannerMapConfig(support_min_component=0)  # one-cell surfaces here: without the large-component condition


def _occupied(points):
    flat, inside = SPEC.flat_index(points)
    occ = np.zeros(SPEC.width * SPEC.height, bool)
    occ[flat[inside]] = True
    return occ


def _wall_and_ghost():
    """A wall at x = 2.05 seen by poses 0-2 (one point each near y = 0.05), and pose 0's ghost at x = 4 behind it."""
    origins = np.array([[0.0, 0.05], [0.0, -1.0], [0.0, 1.0], [0.0, 0.05]])
    points = np.array([[2.05, 0.05], [2.05, 0.02], [2.05, 0.08], [4.0, 0.05]])
    return origins, points, np.array([0, 1, 2, 0])


def test_a_point_behind_a_surface_its_viewers_confirm_is_dropped_and_the_surface_kept():
    o, p, k = _wall_and_ghost()
    for ratio in (0.0, 0.5, 1.0):
        keep = support_occluder_mask(SPEC, o, p, k, _occupied(p), ratio, CFG)
        assert keep.tolist() == [True, True, True, False]
    # a cell the map does not call occupied never occludes
    keep = support_occluder_mask(SPEC, o, p, k, np.zeros(SPEC.width * SPEC.height, bool), 1.0, CFG)
    assert keep.all()


def test_a_cell_other_poses_see_through_does_not_occlude():
    # a lamp arc at (2.05, 0.05) seen only by pose 0; poses 1 and 2 see a far wall through that cell; pose 0's own
    # far-wall point lies behind it
    lamp = (2.05, 0.05)
    o = np.array([[0.0, 0.05], [0.0, -1.0], [0.0, 1.0], [0.0, 0.05]])
    far = [o[i] + (8.0 / lamp[0]) * (np.array(lamp) - o[i]) for i in (1, 2)]
    p = np.array([lamp, far[0], far[1], [8.0, 0.05]])
    k = np.array([0, 1, 2, 0])
    occ = _occupied(p)
    keep = support_occluder_mask(SPEC, o, p, k, occ, 1.0, CFG)
    assert keep.all()  # 2 poses see through, 1 sees it: not solid at ratio 1
    keep = support_occluder_mask(SPEC, o, p, k, occ, 2.0, CFG)
    assert keep.tolist() == [True, False, False, False]  # at ratio 2 it is solid: every far point behind it goes


def test_support_occluder_bad_inputs():
    occ = np.zeros(SPEC.width * SPEC.height, bool)
    cfg = ScannerMapConfig()
    with pytest.raises(InputError, match="2 origins, 3 points"):
        support_occluder_mask(SPEC, np.zeros((2, 2)), np.ones((3, 2)), np.zeros(3, int), occ, 1.0, cfg)
    with pytest.raises(InputError, match="cells for 10000"):
        support_occluder_mask(SPEC, np.zeros((1, 2)), np.ones((1, 2)), np.zeros(1, int), occ[:10], 1.0, cfg)
    with pytest.raises(InputError, match="finite"):
        support_occluder_mask(SPEC, np.zeros((1, 2)), np.array([[np.nan, 1.0]]), np.zeros(1, int), occ, 1.0, cfg)
    with pytest.raises(InputError, match="poses >= 0"):
        support_occluder_mask(SPEC, np.zeros((1, 2)), np.ones((1, 2)), -np.ones(1, int), occ, 1.0, cfg)
    assert support_occluder_mask(SPEC, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), occ, 1.0, cfg).shape == (0,)
    for bad in ({"support_auto_share": 0.0}, {"support_auto_share": 1.5}, {"support_ratio": -1.0},
                {"support_signal_ratio": -0.1}, {"support_occupied": 0.5}):
        with pytest.raises(ConfigError, match="support"):
            ScannerMapConfig(**bad)


def test_calibrated_asr_support_occluder_follows_the_ghost_share(scanner_on_true_poses):
    """The opt-in automatic switch (map.support_auto, support_auto_share, with the forced support off): the
    calibrated-ASR map equals the forced-on map when the ASR≈0 ghost share reaches the threshold and the
    switched-off map otherwise; the default is the forced-on map; forcing it on removes points only
    (simulated held-out seed 101 of the 1.5 m hallway, 5 poses, 1 revolution each)."""
    from fgslam.slam.scanners import Technique
    from frontends.scanners.evaluate import map_quality

    slam, log, known, spec = scanner_on_true_poses("hallway_1.5m_studs_frames", 101, 5)
    default_cfg = slam.config
    # the switch acts only with the forced support off (the default forces it on, with the component rules)
    # and without the pruning of small components, which runs after it (so "on" differs from "off" by dropped points)
    # and the rule as the switch was chosen: without the large-component condition
    cfg = dataclasses.replace(default_cfg, map=dataclasses.replace(default_cfg.map, support_asr_calibrated=False,
                                                                   min_component_cells=0, support_min_component=0))
    share = slam.ghost_share(known, spec)
    assert 0.0 < share < 1.0
    grids, f1 = {}, {}
    slam.config = default_cfg
    grids["default"] = slam.map(Technique.ASR_CALIBRATED, known, spec)[1]
    auto = {"support_auto": True}
    for name, over in (("off_default", {}), ("auto", auto), ("on", {"support_asr_calibrated": True}), ("off", {"support_auto": False}),
                       ("low", {**auto, "support_auto_share": share / 2}),
                       ("high", {**auto, "support_auto_share": min(1.0, share * 1.5)}),
                       ("on_pruned", {"support_asr_calibrated": True, "min_component_cells": default_cfg.map.min_component_cells,
                                      "support_min_component": default_cfg.map.support_min_component})):
        slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, **over))
        grids[name] = slam.map(Technique.ASR_CALIBRATED, known, spec)[1]
        f1[name] = map_quality(spec, grids[name].probability(), log.scene, known, cfg.evaluation)
    lo = {k: g.logodds for k, g in grids.items()}
    assert not np.array_equal(lo["on"], lo["off"])
    assert np.array_equal(lo["low"], lo["on"]) and np.array_equal(lo["high"], lo["off"])
    assert np.array_equal(lo["auto"], lo["on" if share >= cfg.map.support_auto_share else "off"])
    assert np.array_equal(lo["off_default"], lo["off"])  # the automatic switch itself is opt-in
    assert np.array_equal(lo["default"], lo["on_pruned"])  # the default forces it on, then prunes small components
    # it only drops points: fewer occupied cells, and (this held-out log has double reflections) better precision
    assert f1["on"]["occupied_cells"] < f1["off"]["occupied_cells"]
    assert f1["on"]["precision"] > f1["off"]["precision"]


def test_calibrated_asr_map_uses_its_own_occupied_band(scanner_on_true_poses):
    """map.asr_calibrated_thickness reaches the calibrated-ASR map only: with 0.2 m (main's band) its grid equals the
    one built with the shared inverse sensor model, the 0.1 m default marks fewer occupied cells, and the other
    techniques do not change (simulated held-out seed 101 of the 1.5 m hallway, 3 poses, 1 revolution each)."""
    from fgslam.drivers.hallway import HallwayRunConfig
    from fgslam.slam.scanners import Technique, _beam_grid, to_world

    cfg = HallwayRunConfig()
    # the calibrated-ASR occluder, wall test and span fill never on, so nothing changes the points or cells between them
    # and the beams here
    cfg = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, occluder_auto_share=1.0, support_asr_calibrated=False,
                                                           min_component_cells=0, wall_bridge_gap=0.0, wall_fill_gap=0.0))
    slam, _, known, spec = scanner_on_true_poses("hallway_1.5m_studs_frames", 101, 3, cfg)
    cfg = slam.config
    tp = slam.points(Technique.ASR_CALIBRATED)
    thin = slam.map(Technique.ASR_CALIBRATED, known, spec)[1]
    lat = slam.map(Technique.LATERATION, known, spec)[1]
    slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, asr_calibrated_thickness=0.2))
    wide = slam.map(Technique.ASR_CALIBRATED, known, spec)[1]
    assert np.array_equal(slam.map(Technique.LATERATION, known, spec)[1].logodds, lat.logodds)
    assert slam.multipath_share(known, spec) < 1.0 and not cfg.map.support_auto
    pp = known[tp.pose]
    ref = _beam_grid(spec, pp, to_world(pp, tp.points_xy), tp.half_width, cfg.map.ism)
    assert np.array_equal(wide.logodds, ref.logodds)
    occupied = lambda g: int((g.probability() >= 0.65).sum())  # noqa: E731
    assert 0 < occupied(thin) < occupied(wide)
    with pytest.raises(ConfigError, match="asr_calibrated_thickness"):
        ScannerMapConfig(asr_calibrated_thickness=0.0)
