"""fgslam: factor-graph SLAM for 2D radar on GTSAM iSAM2.

The public surface of the backend core, importable from ``fgslam`` directly. Names are resolved lazily
(PEP 562): ``import fgslam`` loads only the exception classes; ``fgslam.Backend`` imports GTSAM on first use.
Sensor front-ends live in the sibling package ``frontends`` and are never imported from here.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from fgslam.errors import ConfigError, FgslamError, InputError, OutputExistsError

# public name -> module that defines it
_LAZY = {
    **{name: "fgslam.backend" for name in (
        "Backend", "BackendConfig", "BatchResult", "ConvergeResult", "CovarianceFrame", "Edge", "EdgeKind",
        "Marginalization", "UpdateError", "UpdateFailure", "as_robust", "pose_key",
    )},
    **{name: "fgslam.types" for name in ("Rail", "Robust", "RobustKernel", "Trajectory", "validate_covariance")},
    **{name: "fgslam.factors" for name in ("gaussian_noise", "rail_prior_factor")},
    "position_prior_factor": "fgslam.factors_gps",
    "velocity_translation_factor": "fgslam.factors_doppler",
    "scaled_odometry_factor": "fgslam.factors_odometry",
    "scale_prior_factor": "fgslam.factors_odometry",
    "scale_walk_factor": "fgslam.factors_odometry",
    "scale_key": "fgslam.factors_odometry",
    **{name: "fgslam.metrics" for name in (
        "Statistics", "TrackErrors", "PoseErrors", "RelationErrors", "associate", "track_errors", "ate", "rpe",
        "align_se2", "align_positions_se2", "relation_errors",
    )},
    **{name: "fgslam.io.tum" for name in ("read_tum_trajectory_file", "write_tum_trajectory_file")},
    **{name: "fgslam.io.g2o" for name in ("read_g2o_file", "write_g2o_file", "read_backend_g2o", "write_backend_g2o")},
    "read_toro_file": "fgslam.io.toro",
    **{name: "fgslam.posegraph" for name in (
        "PoseGraph", "OptimizeConfig", "OptimizeMode", "PoseGraphResult", "optimize_pose_graph",
        "backend_from_pose_graph", "pose_graph_from_backend",
    )},
}

__all__ = ["FgslamError", "InputError", "ConfigError", "OutputExistsError", "__version__", *_LAZY]


def __getattr__(name: str):
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("fgslam")
        except PackageNotFoundError:  # running from a source tree that is not installed
            value = "0.0.0+unknown"
    elif name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    else:
        raise AttributeError(f"module 'fgslam' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # static type checkers see the real names
    from fgslam.backend import (  # noqa: F401
        Backend, BackendConfig, BatchResult, ConvergeResult, CovarianceFrame, Edge, EdgeKind, Marginalization,
        UpdateError, UpdateFailure, as_robust, pose_key,
    )
    from fgslam.factors import gaussian_noise, rail_prior_factor  # noqa: F401
    from fgslam.factors_doppler import velocity_translation_factor  # noqa: F401
    from fgslam.factors_gps import position_prior_factor  # noqa: F401
    from fgslam.factors_odometry import scale_key, scale_prior_factor, scale_walk_factor, scaled_odometry_factor  # noqa: F401
    from fgslam.io.g2o import read_backend_g2o, read_g2o_file, write_backend_g2o, write_g2o_file  # noqa: F401
    from fgslam.io.toro import read_toro_file  # noqa: F401
    from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file  # noqa: F401
    from fgslam.metrics import (  # noqa: F401
        PoseErrors, RelationErrors, Statistics, TrackErrors, align_positions_se2, align_se2, associate, ate, rpe,
        relation_errors, track_errors,
    )
    from fgslam.posegraph import (  # noqa: F401
        OptimizeConfig, OptimizeMode, PoseGraph, PoseGraphResult, backend_from_pose_graph, optimize_pose_graph,
        pose_graph_from_backend,
    )
    from fgslam.types import Rail, Robust, RobustKernel, Trajectory, validate_covariance  # noqa: F401
