"""Synthetic wheel odometry from reference poses: documented, seeded noise on the pose increments.

The Radish "corrected" CARMEN logs hold SLAM-corrected poses and no raw odometry, so a pipeline that needs
odometry gets it from here. For every increment ``d = x_{k-1}^-1 x_k`` (body frame of ``x_{k-1}``) with
travelled length ``l = |d_xy|`` and turn ``|d_θ|``:

- translation: ``d_xy' = (1 + scale_bias) · d_xy + n_xy``, ``n_xy ~ N(0, (sigma_xy_per_m · l)² I)`` — a systematic
  scale error (wheel radius) of ``scale_bias`` plus independent per-step noise proportional to the step;
- rotation: ``d_θ' = d_θ + heading_bias_per_m · l + n_θ``, ``n_θ ~ N(0, (sigma_theta_per_m · l)² +
  (sigma_theta_per_rad · |d_θ|)²)`` — a heading drift per metre (uneven wheels) plus per-step noise.

- slip events (off by default): each increment slips with probability ``1 - exp(-slip_rate_per_m · l)``; a slip
  adds ``N(0, slip_sigma_xy²)`` to each translation component and ``N(0, slip_sigma_theta²)`` to the turn (a wheel
  spinning on a threshold, a bump).

Defaults: 2 % scale error, 2 % translational noise, 1°/m rotational noise (1σ), 0.2°/m heading bias and 2 % of
every turn: "a drift of a few percent and about a degree per metre". ``OdometryNoiseConfig.harsh()`` is a second,
harsher family: 3 % scale error, 0.5°/m heading bias, and a slip about every 20 m. The same generator with the same
seed always produces the same odometry (``numpy.random.default_rng(seed)``; with no slips the draws are those of
the model without slips).

Which odometry a run uses (``OdometrySource``): the log's own (``LOG``, never re-noised) or synthetic noise on the
log's reference poses (``SYNTHETIC``, only when asked) -- see ``odometry_poses``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import ConfigError, InputError

__all__ = ["OdometryNoiseConfig", "OdometrySource", "noisy_increments", "integrate_increments",
           "odometry_covariance", "odometry_poses"]


class OdometrySource(enum.Enum):
    """Where a run's odometry comes from: the log's own odometry, synthetic noise on its reference poses, or
    ``AUTO``: the log's own when it is real, synthetic when the log's odometry fields are SLAM-corrected poses."""

    AUTO = "auto"
    LOG = "log"
    SYNTHETIC = "synthetic"

    def resolve(self, odometry_is_real: bool) -> "OdometrySource":
        """``AUTO`` decided for a log (``LOG`` or ``SYNTHETIC``); the other members stay as they are."""
        if self is OdometrySource.AUTO:
            return OdometrySource.LOG if odometry_is_real else OdometrySource.SYNTHETIC
        return self


@dataclass(frozen=True)
class OdometryNoiseConfig:
    """Noise added to reference pose increments (see the module docstring for the model)."""

    scale_bias: float = 0.02
    sigma_xy_per_m: float = 0.02
    sigma_theta_per_m: float = float(np.deg2rad(1.0))
    sigma_theta_per_rad: float = 0.02
    heading_bias_per_m: float = float(np.deg2rad(0.2))
    seed: int = 0
    slip_rate_per_m: float = 0.0
    slip_sigma_xy: float = 0.05
    slip_sigma_theta: float = float(np.deg2rad(2.0))

    def __post_init__(self) -> None:
        for name in ("sigma_xy_per_m", "sigma_theta_per_m", "sigma_theta_per_rad", "slip_rate_per_m",
                     "slip_sigma_xy", "slip_sigma_theta"):
            if not getattr(self, name) >= 0:
                raise InputError(f"odometry noise {name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def harsh(cls, seed: int = 0) -> "OdometryNoiseConfig":
        """The harsher family: 3 % scale error, 0.5°/m heading bias, slips about every 20 m (5 cm / 2° each)."""
        return cls(scale_bias=0.03, heading_bias_per_m=float(np.deg2rad(0.5)), slip_rate_per_m=0.05, seed=seed)


def noisy_increments(poses_xyt: np.ndarray, config: OdometryNoiseConfig | None = None) -> np.ndarray:
    """Noisy odometry increments ``(N-1,3)`` (body frame of the earlier pose) from reference ``poses_xyt (N,3)``."""
    config = config or OdometryNoiseConfig()
    poses = se2.as_poses(poses_xyt)
    if poses.ndim != 2 or len(poses) < 1:
        raise InputError(f"need poses of shape (N,3) with N >= 1, got {poses.shape}")
    d = se2.between(poses[:-1], poses[1:])
    rng = np.random.default_rng(config.seed)
    length = np.linalg.norm(d[:, :2], axis=1)
    noise_xy = rng.standard_normal((len(d), 2)) * (config.sigma_xy_per_m * length)[:, None]
    sigma_t = np.hypot(config.sigma_theta_per_m * length, config.sigma_theta_per_rad * np.abs(d[:, 2]))
    noise_t = rng.standard_normal(len(d)) * sigma_t
    out = d.copy()
    out[:, :2] = (1.0 + config.scale_bias) * d[:, :2] + noise_xy
    out[:, 2] = d[:, 2] + config.heading_bias_per_m * length + noise_t
    if config.slip_rate_per_m > 0:
        slip = rng.random(len(d)) < -np.expm1(-config.slip_rate_per_m * length)
        kick = rng.standard_normal((len(d), 3)) * np.array([config.slip_sigma_xy] * 2 + [config.slip_sigma_theta])
        out[slip] += kick[slip]
    out[:, 2] = se2.wrap(out[:, 2])
    return out


def integrate_increments(start_xyt: np.ndarray, increments_xyt: np.ndarray) -> np.ndarray:
    """Dead-reckoned poses ``(N,3)``: ``start`` followed by the running composition of ``increments (N-1,3)``."""
    poses = [np.asarray(start_xyt, dtype=float).reshape(3)]
    for d in np.asarray(increments_xyt, dtype=float).reshape(-1, 3):
        poses.append(se2.compose(poses[-1], d))
    return np.array(poses)


def odometry_covariance(
    increment_xyt: np.ndarray, config: OdometryNoiseConfig | None = None, inflate: float = 1.5, floor: float = 1e-3
) -> np.ndarray:
    """A diagonal covariance ``(3,3)`` for one odometry increment that covers the noise model of ``config``.

    The scale bias enters as an extra translational sigma ``|scale_bias| · l`` and the heading bias as
    ``|heading_bias_per_m| · l`` (a factor cannot know the sign); ``inflate`` multiplies all sigmas and ``floor``
    (m, rad) keeps standstill increments from becoming infinitely certain.
    """
    config = config or OdometryNoiseConfig()
    d = np.asarray(increment_xyt, dtype=float).reshape(3)
    length = float(np.hypot(d[0], d[1]))
    s_xy = np.hypot(config.sigma_xy_per_m, config.scale_bias) * length
    s_t = np.sqrt(
        (config.sigma_theta_per_m * length) ** 2
        + (config.sigma_theta_per_rad * abs(d[2])) ** 2
        + (config.heading_bias_per_m * length) ** 2
    )
    sig = inflate * np.array([s_xy, s_xy, s_t]) + floor
    return np.diag(sig**2)


def odometry_poses(
    log_odometry_xyt: np.ndarray,
    reference_xyt: np.ndarray,
    source: OdometrySource,
    config: OdometryNoiseConfig | None = None,
    odometry_is_real: bool = True,
    where: str = "log",
) -> np.ndarray:
    """The odometry poses ``(N,3)`` a run feeds its SLAM, by ``source``:

    - ``LOG``: ``log_odometry_xyt`` as recorded (a user's raw log is never re-noised); refused with a
      ``ConfigError`` when ``odometry_is_real`` is False (the log's "odometry" is a SLAM output, e.g. the Radish
      corrected logs, which would make the run trivially right);
    - ``SYNTHETIC``: dead reckoning of ``noisy_increments(reference_xyt, config)`` from the first reference pose.
    """
    source = source.resolve(odometry_is_real)
    if source is OdometrySource.LOG:
        if not odometry_is_real:
            raise ConfigError(f"{where}: its odometry fields are SLAM-corrected poses (NEFF lines), not odometry; "
                              "use --odometry synthetic")
        return se2.as_poses(log_odometry_xyt, "log odometry").reshape(-1, 3).copy()
    if source is OdometrySource.SYNTHETIC:
        ref = se2.as_poses(reference_xyt, "reference poses").reshape(-1, 3)
        if len(ref) < 2:
            return ref.copy()
        return integrate_increments(ref[0], noisy_increments(ref, config))
    raise ConfigError(f"unknown odometry source {source!r}")
