"""Partial config mappings override only the keys they name (``fgslam.config.from_dict``)."""

import pytest

from fgslam.config import from_dict, to_dict
from fgslam.errors import ConfigError
from fgslam.slam.laser import LaserSlamConfig
from fgslam.slam.tunnel import TunnelSlamConfig


def test_nested_override_keeps_the_components_own_defaults():
    cfg = from_dict(LaserSlamConfig, {"backend": {"relinearize_threshold": 0.05}})
    assert cfg.backend.relinearize_threshold == 0.05
    # the laser's backend default is QR (not BackendConfig's class default): a partial mapping must not lose it
    assert cfg.backend.factorization == LaserSlamConfig().backend.factorization
    assert LaserSlamConfig().backend.factorization != type(LaserSlamConfig().backend)().factorization


def test_two_levels_deep_override_keeps_siblings():
    default = TunnelSlamConfig()
    cfg = from_dict(TunnelSlamConfig, {"matching": {"matcher": {"temperature": 1.5}}})
    assert cfg.matching.matcher.temperature == 1.5
    assert cfg.matching.matcher.method == default.matching.matcher.method
    assert cfg.matching.matcher.window == default.matching.matcher.window
    assert cfg.matching.submap == default.matching.submap


def test_empty_and_full_mappings_round_trip():
    default = LaserSlamConfig()
    assert from_dict(LaserSlamConfig, {}) == default
    assert from_dict(LaserSlamConfig, to_dict(default)) == default


def test_bad_nested_values_still_raise():
    with pytest.raises(ConfigError, match=r"config\.backend"):
        from_dict(LaserSlamConfig, {"backend": {"no_such_key": 1}})
    with pytest.raises(ConfigError, match="expected a mapping"):
        from_dict(LaserSlamConfig, {"backend": [1, 2]})
