"""The opt-in switch of the matcher's member-error split by the run's detection density
(``MatchingConfig.member_split_below_detections``; simulated tunnel, default seed 3, 4 m).

The switch picks, per scan, between the matcher as configured and the same matcher with
``separate_member_error=True``: below the threshold the run must equal the split everywhere, above it the
configuration as given, and the config must refuse a bad threshold in one line naming the field.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam.config import from_dict
from fgslam.drivers.tunnel import run_log
from fgslam.errors import ConfigError
from fgslam.slam.tunnel import MatchingConfig, TunnelSlamConfig
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def log():
    return simulate_tunnel(default_config(seed=3, length=4.0)).log


def _run(log, matching: MatchingConfig):
    res = run_log(log, replace(TunnelSlamConfig(), matching=matching))
    return res.trajectory.poses_xyt, [np.asarray(e.covariance) for e in res.backend.edges]


def test_the_switch_is_the_split_below_and_the_pinned_term_above(log) -> None:
    base = TunnelSlamConfig().matching
    assert not base.matcher.separate_member_error and base.member_split_below_detections == 0.0
    pinned = _run(log, base)
    split = _run(log, replace(base, matcher=replace(base.matcher, separate_member_error=True)))
    # the two terms give different factors on this log, so the comparisons below can fail
    assert not np.array_equal(pinned[0], split[0])
    n_per_scan = len(log.scan) / log.n_scans
    below = _run(log, replace(base, member_split_below_detections=1e6))  # every scan below: the split throughout
    above = _run(log, replace(base, member_split_below_detections=1e-6))  # no scan below: the pinned term
    assert 1e-6 < n_per_scan < 1e6
    np.testing.assert_array_equal(below[0], split[0])
    np.testing.assert_array_equal(above[0], pinned[0])
    assert len(below[1]) == len(split[1]) and all(np.array_equal(a, b) for a, b in zip(below[1], split[1]))


def test_the_switch_reads_the_mean_over_every_scan_fed_so_far(log) -> None:
    # a threshold just above the largest running mean of the detections per scan: every scan is below it, so the
    # run is the split throughout. (On this log the form that divided by the frame's first scan index + 1, fixed in
    # ab7d8dc, passes too: its early over-count stays below the first scans' mean here.)
    base = TunnelSlamConfig().matching
    counts = np.bincount(log.scan, minlength=log.n_scans)
    running = np.cumsum(counts) / np.arange(1, log.n_scans + 1)
    split = _run(log, replace(base, matcher=replace(base.matcher, separate_member_error=True)))
    just_above = _run(log, replace(base, member_split_below_detections=float(running.max()) + 1e-6))
    np.testing.assert_array_equal(just_above[0], split[0])


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_a_bad_threshold_is_one_config_error(value) -> None:
    with pytest.raises(ConfigError, match="member_split_below_detections"):
        MatchingConfig(member_split_below_detections=value)


def test_the_threshold_reads_from_a_config_dict() -> None:
    cfg = from_dict(TunnelSlamConfig, {"matching": {"member_split_below_detections": 19.3}}, "c.yaml")
    assert cfg.matching.member_split_below_detections == 19.3
    with pytest.raises(ConfigError, match="member_split_below_detections"):
        from_dict(TunnelSlamConfig, {"matching": {"member_split_below_detections": -2}}, "c.yaml")


def test_the_bench_variants_are_the_measured_settings() -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_tunnel_drift import variant_config

    base = TunnelSlamConfig()
    split, _ = variant_config("split")
    sparse, _ = variant_config("split-sparse")
    assert split == replace(base, matching=replace(base.matching, matcher=replace(base.matching.matcher,
                                                                                  separate_member_error=True)))
    assert sparse == replace(base, matching=replace(base.matching, member_split_below_detections=19.3))
