"""Along-track bias of the scan-to-submap CSM factors against simulator ground truth (simulated tunnel, seed 3).

Multipath ghosts sit a fixed extra range behind their target along the ray, so they slide backwards as the robot
moves; matched like scatterers they make every match over-state the motion. The shadow gate must remove that bias.
The far wall's specular echo (the foot of the perpendicular, at the same robot-frame place in every scan) pulls
every match back the other way; the follower filter (frontends.follow) must remove that side, so that the
pipeline's factors are left with no along-track bias.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fgslam.errors import ConfigError
from fgslam.drivers.tunnel import run_log
from fgslam.slam.tunnel import ShadowGateConfig, TunnelSlamConfig
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.sim.csm_pairs import laser_observe, structured_scene
from frontends.sim.tunnel import default_config, simulate_tunnel

SEED, LENGTH = 3, 10.0  # ~900 scans (simulated, seed 3)


@pytest.fixture(scope="module")
def sim():
    return simulate_tunnel(default_config(seed=SEED, length=LENGTH))


def _match_bias(sim, bias_of_edges, gate: bool, follower: bool = False,
                border_only: bool = True, clip: bool | None = False) -> tuple[float, float, int]:
    """(least-squares along-track error per metre of baseline, RMS along-track error (m), count) of the CSM
    between-factors that are not degenerate along the track. ``clip``: the coverage clip on / off
    (``matching.coverage_clip``, with the default ``coverage_any_member``; None: the defaults' setting, off); the
    gates' bounds were set without it."""
    cfg = TunnelSlamConfig()
    if clip is not None:
        cfg = replace(cfg, matching=replace(cfg.matching, coverage_clip=clip))
    # The gates are measured on the matches the border-only flag rule keeps (``flat_evidence_ratio=0``, the rule
    # these bounds were set with): the flat-beyond-the-border test (2026-12-18 d) keeps more matches (82 / 54 / 59
    # instead of 67 / 49 / 55) and with them halves both biases (ungated +0.58 %/m, gate alone -0.24 %/m); the
    # opt-in flatness test is checked in test_flatness_test_removes_the_along_track_bias.
    # the tunnel pins the border-only rule (TunnelSlamConfig: held-out 50 m logs unchanged, the 4 m demo worse);
    # border_only=False measures the opt-in flatness test with MatcherConfig's default ratio
    flat_ratio = 0.0 if border_only else MatcherConfig().flat_evidence_ratio
    matcher = replace(cfg.matching.matcher, flat_evidence_ratio=flat_ratio)
    cfg = replace(cfg, matching=replace(cfg.matching, shadow=ShadowGateConfig(enabled=gate),
                                        follower=replace(cfg.matching.follower, enabled=follower), matcher=matcher))
    return bias_of_edges(run_log(sim.log, cfg).backend.edges, sim.log.groundtruth.poses_xyt)


@pytest.fixture(scope="module")
def biases(sim, match_factor_bias):
    """Matching of main before both gates, the shadow gate alone, and the pipeline's defaults (both)."""
    return (_match_bias(sim, match_factor_bias, gate=False), _match_bias(sim, match_factor_bias, gate=True),
            _match_bias(sim, match_factor_bias, gate=True, follower=True))


def test_shadow_gate_removes_the_ghost_bias(biases) -> None:
    (slope_off, _, n_off), (slope_on, rms_on, n_on), _ = biases
    # the self-calibrating matcher flags more of these tunnel matches degenerate along the track (50 of ~67 kept)
    assert n_off > 40 and n_on > 40
    assert slope_off > 0.01, slope_off  # ghosts: the matches over-state the motion by more than 1 %
    assert slope_on < 0.4 * slope_off, (slope_on, slope_off)  # the over-statement is gone
    assert rms_on < 0.08, rms_on


def test_gated_factors_have_no_along_track_bias(biases) -> None:
    # was a strict xfail: the shadow gate alone leaves -0.61 %/m (the far-wall echo pulls back) against +1.28 %/m
    # ungated; with the follower filter too the pipeline's factors are at -0.30 %/m (simulated seed 3, 10 m)
    (slope_off, _, _), _, (slope_on, _, n_on) = biases
    assert n_on > 40
    assert abs(slope_on) < 0.4 * slope_off, (slope_on, slope_off)


def test_flatness_test_removes_the_along_track_bias(sim, match_factor_bias, biases) -> None:
    """Both gates with the opt-in flatness test (``matching.matcher.flat_evidence_ratio`` 0.2, the matcher's
    default): measured +0.02 %/m, RMS 0.027 m over 59 matches, against -0.30 %/m with the tunnel's border-only rule
    (simulated seed 3, 10 m)."""
    slope, rms, n = _match_bias(sim, match_factor_bias, gate=True, follower=True, border_only=False)
    slope_border_only = biases[2][0]
    assert n > 40
    assert abs(slope) < 0.003, slope
    assert abs(slope) < 0.5 * abs(slope_border_only), (slope, slope_border_only)
    assert rms < 0.08, rms


def test_coverage_clip_removes_most_of_the_remaining_pull_back(sim, match_factor_bias, biases) -> None:
    """The pipeline's defaults with the opt-in any-member coverage clip (tunnel_drift.md 15): the scan points
    beyond every submap member's view, which have no counterpart in the reference, no longer pull the matches back:
    measured +0.08 %/m against -0.30 %/m without the clip (simulated seed 3, 10 m)."""
    slope, rms, n = _match_bias(sim, match_factor_bias, gate=True, follower=True, clip=True)
    slope_without = biases[2][0]
    assert n > 40
    assert abs(slope) < 0.5 * abs(slope_without), (slope, slope_without)
    assert rms < 0.08, rms
