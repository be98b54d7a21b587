"""The long-tunnel preset (benchmarks/presets/tunnel_long.yaml) is a valid run configuration and is exactly the
``rays-doppler`` variant the drift benchmark measured (benchmarks/results/tunnel_drift.md, section 7)."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_tunnel_drift import PRESET, variant_config  # noqa: E402
from fgslam.config import from_dict, load_yaml  # noqa: E402
from fgslam.slam.tunnel import TunnelSlamConfig  # noqa: E402
from frontends.rayoffset import RayOffsetAction  # noqa: E402


def test_preset_loads_and_turns_on_doppler_and_rays():
    cfg = from_dict(TunnelSlamConfig, load_yaml(PRESET), str(PRESET))
    assert cfg.use_doppler
    assert cfg.matching.ray_offset.enabled and cfg.matching.ray_offset.action is RayOffsetAction.IGNORE
    # everything else stays at the defaults
    base = TunnelSlamConfig()
    assert cfg.matching.follower == base.matching.follower and cfg.odometry == base.odometry


def test_preset_is_the_measured_variant():
    assert variant_config("preset") == variant_config("rays-doppler")
