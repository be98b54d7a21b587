"""``bench_carmen.py --set``: bare names are loop-closure fields, dotted paths and the SLAM config's own fields
reach the whole LaserSlamConfig, values take the type of the field they replace."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from fgslam.slam.laser import FinalBatch, LaserSlamConfig


@pytest.fixture(scope="module")
def bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_carmen.py"
    spec = importlib.util.spec_from_file_location("bench_carmen_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_paths_and_types(bench):
    base = LaserSlamConfig()
    c = bench.with_overrides(base, ["wide_sigma_m=1", "frontend.scan_to_scan=true", "matcher.max_window_doublings=1",
                                    "odometry_cov_inflate=1", "matcher.angular_step=0.002", "final_batch=gnc",
                                    "frontend.submap_scans=20"])
    assert c.loop_closure.wide_sigma_m == 1.0 and c.frontend.scan_to_scan is True
    assert c.matcher.max_window_doublings == 1 and isinstance(c.matcher.max_window_doublings, int)
    assert c.odometry_cov_inflate == 1.0 and c.matcher.angular_step == 0.002
    assert c.final_batch is FinalBatch.GNC and c.frontend.submap_scans == 20
    # nothing else moved
    assert c.loop_closure.recheck_sigma_scale == base.loop_closure.recheck_sigma_scale
    assert c.frontend.window_xy_m == base.frontend.window_xy_m and c.matcher.flat_evidence_ratio == 0.0
    assert bench.with_overrides(base, []) == base
    assert bench.with_overrides(base, ["matcher.angular_step=none"]).matcher.angular_step is None


def test_unknown_field_is_refused(bench):
    with pytest.raises(AttributeError):
        bench.with_overrides(LaserSlamConfig(), ["frontend.no_such_field=1"])
