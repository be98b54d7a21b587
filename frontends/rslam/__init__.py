"""R-SLAM for 360° FMCW scanning radar (seed paper 001): de-skew, multi-look, dense correlation matching, power map."""

from frontends.rslam.matcher import CorrelationMatcher, MatcherConfig, MatchResult
from frontends.rslam.odometry import OdometrySource
from frontends.rslam.powermap import PowerMap, PowerMapConfig
from frontends.rslam.render import Patch, PolarRenderer, row_poses_from_odometry, scan_intensity
from frontends.rslam.slam import PreparedScan, RSlamConfig, RSlamFrontend, multilook

__all__ = [
    "CorrelationMatcher", "MatcherConfig", "MatchResult", "OdometrySource", "PowerMap", "PowerMapConfig", "Patch",
    "PolarRenderer", "row_poses_from_odometry", "scan_intensity", "PreparedScan", "RSlamConfig", "RSlamFrontend",
    "multilook",
]
