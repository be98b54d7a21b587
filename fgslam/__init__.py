"""fgslam: factor-graph SLAM for 2D radar on GTSAM iSAM2.

The backend (``Backend``, factors, grids, metrics, I/O) lives here; sensor front-ends live in the sibling
package ``frontends``.
"""

from importlib.metadata import PackageNotFoundError, version

from fgslam.errors import ConfigError, FgslamError, InputError, OutputExistsError
from fgslam.types import Rail, Trajectory

try:
    __version__ = version("fgslam")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["FgslamError", "InputError", "ConfigError", "OutputExistsError", "Rail", "Trajectory", "__version__"]
