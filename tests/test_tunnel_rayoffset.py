"""The ray-offset filter (frontends.rayoffset): a round scatterer's near-surface return is moved back to the ray's
static point, point scatterers are left alone; in the tunnel pipeline it reduces the along-track bias of the
scan-to-submap factors on a pillar-rich simulated scene (simulated, seed 7)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam import se2
from fgslam.drivers.tunnel import run_log
from fgslam.errors import ConfigError, InputError
from fgslam.slam.tunnel import TunnelSlamConfig
from frontends.rayoffset import RayOffsetAction, RayOffsetConfig, RayOffsetFilter, RayOffsetFit
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel

MOUNT = np.array([0.0, 0.0, np.pi / 2])  # side-looking, boresight across the track


def _drive(seed: int, radius: float, config: RayOffsetConfig, dr_scale: float = 1.0):
    """A robot on a straight line past lamps at 8.8 m and two pillars (radius ``radius``) at 6.8 m, with the
    ARS408 noise table; returns the offsets the filter gave the lamp and the pillar detections. ``dr_scale``: the
    dead-reckoning pose the filter gets travels that many times the true distance (an encoder scale error)."""
    sens = RadarSensorModel()
    rng = np.random.default_rng(seed)
    lamps = np.column_stack([np.arange(-5.0, 45.0, 2.5), np.full(20, 8.8)])
    pillars = np.array([[10.0, 6.8], [24.0, 6.8]])
    f = RayOffsetFilter(config, MOUNT, sens.azimuth_sigma, sens.range_sigma)
    out = {"lamp": [], "pillar": []}
    for k in range(400):
        pose = np.array([0.1 * k, 0.0, 0.0])
        r_all, a_all, kinds = [], [], []
        for name, centres, rad in (("lamp", lamps, 0.0), ("pillar", pillars, radius)):
            d = centres - pose[:2]
            a = np.arctan2(d[:, 1], d[:, 0]) - MOUNT[2]
            r = np.hypot(d[:, 0], d[:, 1]) - rad  # the near surface, on the ray to the centre
            ok = sens.in_view(r, a)
            a_all.append(a[ok] + rng.normal(0, 1, ok.sum()) * sens.azimuth_sigma(a[ok]))
            r_all.append(r[ok] + rng.normal(0, sens.range_sigma, ok.sum()))
            kinds += [name] * int(ok.sum())
        r, a = np.concatenate(r_all), np.concatenate(a_all)
        pts = np.column_stack([r * np.cos(a + MOUNT[2]), r * np.sin(a + MOUNT[2])])
        R = se2.rotation(MOUNT[2])
        off = f.offsets(r, pts, R @ sens.point_covariances(r, a) @ R.T, pose * [dr_scale, 1.0, 1.0])
        for name, o in zip(kinds, off):
            out[name].append(o)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pillar_returns_move_to_the_centre_and_lamps_stay(seed) -> None:
    off = _drive(seed, 0.5, RayOffsetConfig(enabled=True))
    pillar, lamp = off["pillar"], off["lamp"]
    moved = pillar[pillar != 0]
    assert len(moved) > 0.2 * len(pillar), len(moved)  # the later part of the pass, once the fit is good
    assert -0.7 < np.median(moved) < -0.3, np.median(moved)  # e = -r = -0.5 m
    assert np.mean(lamp != 0) < 0.05, np.mean(lamp != 0)  # point scatterers: rarely touched


def test_disabled_filter_returns_zeros_and_bad_inputs_fail() -> None:
    f = RayOffsetFilter(RayOffsetConfig(enabled=False), MOUNT)
    assert not f.offsets(np.ones(3), np.ones((3, 2)), np.tile(np.eye(2), (3, 1, 1)), np.zeros(3)).any()
    f = RayOffsetFilter(RayOffsetConfig(enabled=True), MOUNT)
    with pytest.raises(InputError, match="ray offset filter"):
        f.offsets(np.ones(3), np.ones((2, 2)), np.tile(np.eye(2), (3, 1, 1)), np.zeros(3))
    with pytest.raises(InputError, match="finite"):
        f.offsets(np.array([1.0, np.nan]), np.ones((2, 2)), np.tile(np.eye(2), (2, 1, 1)), np.zeros(3))
    with pytest.raises(ConfigError, match="RayOffsetConfig"):
        RayOffsetFilter("yes")


@pytest.mark.parametrize("kw", [dict(gate_sigmas=0.0), dict(gate_m=-1.0), dict(max_age=0), dict(max_age=2.5),
                                dict(min_observations=2), dict(min_uy_spread=-0.1), dict(min_sigmas=float("nan")),
                                dict(max_offset_m=0.0), dict(max_fit_azimuth_deg=0.0),
                                dict(max_fit_azimuth_deg=120.0), dict(min_observations=True),
                                dict(fit="circle"), dict(rate_sigma=0.0), dict(rate_sigma=float("inf")),
                                dict(rate_prior_sigma=-0.01), dict(rate_prior_sigma=float("nan")),
                                dict(min_offset_m=-0.1), dict(min_offset_m=0.8), dict(min_offset_m="0.1")])
def test_bad_config_values_are_refused(kw) -> None:
    with pytest.raises(ConfigError, match="ray offset filter"):
        RayOffsetConfig(**kw)


def _factor_bias(sim, on: bool, match_factor_bias, **ray_offset) -> float:
    cfg = TunnelSlamConfig()
    cfg = replace(cfg, matching=replace(cfg.matching, ray_offset=replace(cfg.matching.ray_offset, enabled=on,
                                                                         **ray_offset)))
    return match_factor_bias(run_log(sim.log, cfg).backend.edges, sim.log.groundtruth.poses_xyt)[0]


def test_ray_offsets_reduce_the_pillar_pull_back_in_the_pipeline(match_factor_bias) -> None:
    """A pillar-rich tunnel without cars (pillars r 0.5 m every 5 m): the pillars' sliding near surface makes the
    matches under-state the motion; with the ray-offset filter the factors' along-track bias is smaller."""
    cfg = default_config(seed=7, length=20.0)
    cfg = replace(cfg, scene=replace(cfg.scene, n_cars=0, pillar_spacing=5.0, pillar_radius=0.5))
    sim = simulate_tunnel(cfg)
    off, on = _factor_bias(sim, False, match_factor_bias), _factor_bias(sim, True, match_factor_bias)
    assert off < -0.003, off  # the pull-back this filter is for
    assert abs(on) < 0.6 * abs(off), (on, off)


@pytest.mark.parametrize("seed", [0, 1])
def test_circle_fit_flags_more_of_each_pillar_pass_with_a_biased_encoder(seed) -> None:
    """The circle fit (both coordinates, the encoder's 1.5 % scale error taken out as the slide common to all
    tracks) flags a pillar earlier in its pass than the lateral fit and finds its radius; lamps stay."""
    lateral = _drive(seed, 0.35, RayOffsetConfig(enabled=True), dr_scale=1.015)
    circle = _drive(seed, 0.35, RayOffsetConfig(enabled=True, fit=RayOffsetFit.CIRCLE), dr_scale=1.015)
    share_l, share_c = np.mean(lateral["pillar"] != 0), np.mean(circle["pillar"] != 0)
    assert share_c > share_l + 0.15, (share_c, share_l)
    moved = circle["pillar"][circle["pillar"] != 0]
    assert -0.45 < np.median(moved) < -0.25, np.median(moved)  # e = -r = -0.35 m
    assert np.mean(circle["lamp"] != 0) < 0.03, np.mean(circle["lamp"] != 0)


@pytest.mark.parametrize("action", [RayOffsetAction.IGNORE, RayOffsetAction.CORRECT, RayOffsetAction.CENTRE_OR_IGNORE])
def test_circle_fit_reduces_the_pillar_pull_back_against_the_plain_matcher(action, match_factor_bias) -> None:
    """The pillar-rich scene without cars above (simulated, seed 7): the scan-to-submap factors' along-track
    bias against ground truth, circle fit against the plain matcher (ray-offset filter off)."""
    cfg = default_config(seed=7, length=20.0)
    cfg = replace(cfg, scene=replace(cfg.scene, n_cars=0, pillar_spacing=5.0, pillar_radius=0.5))
    sim = simulate_tunnel(cfg)
    off = _factor_bias(sim, False, match_factor_bias)
    on = _factor_bias(sim, True, match_factor_bias, fit=RayOffsetFit.CIRCLE, action=action)
    assert off < -0.003, off
    assert abs(on) < 0.6 * abs(off), (on, off)
