"""Simulated two-sensor rotating FMCW radar scanner (seed paper 002): hallway or office, lateration and ASR rigs.

Per scan pose the platform turns 360° in 0.7° steps, ``scans_per_pose`` (5) times. Every step both rigs measure:
each sensor forms the range profile of all visible scatterers (walls sampled every 5 cm with an incidence-dependent
RCS, radiators, doors, ceiling lamps above the scan plane, an optional corner reflector), reports its peaks
(``frontends.scanners.radar.FmcwRadarModel.detect``) and the log records them. The ASR sensors share the RCS
fluctuation (same aspect), the two lateration sensors fluctuate independently (0.8 m apart). Sensor 1 of the ASR
rig has a fabrication tolerance (boresight error, gain mismatch) that the front-end does not know.

Optional double reflections (``multipath``): every visible scatterer is mirrored across the nearest long walls
(image method: sensor -> specular point on the wall -> scatterer -> the same way back, range ``|S - Q'|``, arriving
from the image ``Q'``), with the wall's ``bounce_loss_db`` twice. Glass (``occludes: false``) does not block the
line of sight. Named scene families with seed-drawn variations and sensor errors: :func:`simulate_family_log`
(``frontends.scanners.families``).

Left out on purpose: sidelobes of the range response, occlusion by point targets, the elevation structure of
walls, the platform's own motion during a revolution.
"""

from __future__ import annotations

import argparse
import zlib
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.config import from_dict, load_yaml, to_dict
from fgslam.errors import ConfigError
from fgslam.io.hallwaylog import (
    MEASUREMENT_COLUMNS,
    RIG_ASR,
    RIG_LATERATION,
    HallwayLog,
    HallwayScene,
    ScannerMeta,
    write_hallway_log,
)
from fgslam.outputs import prepare_output_dir
from fgslam.types import Trajectory
from frontends.scanners.radar import FmcwRadarModel, Swerling, swerling_factor
from frontends.scanners.rig import sensor_geometry
from frontends.scanners.scene import hallway_poses, hallway_scene, office_scene, sample_scatterers, visible_from

__all__ = ["HallwaySimConfig", "simulate_hallway_log", "simulate_scene_log", "simulate_family_log", "add_arguments", "run"]

SCENES = ("hallway", "office")


@dataclass(frozen=True)
class HallwaySimConfig:
    """Simulation settings. Odometry drift: per-metre noise sigmas, a scale bias and a yaw bias per metre."""

    scene: str = "hallway"
    seed: int = 1
    pose_spacing: float = 1.5
    scatterer_spacing: float = 0.05
    reflector_xy: tuple[float, float] = (2.5, 1.0)
    office_pose: tuple[float, float, float] = (-0.5, 0.0, 0.0)
    radar: FmcwRadarModel = field(default_factory=FmcwRadarModel)
    scanner: ScannerMeta = field(default_factory=ScannerMeta)
    asr_boresight_error_deg: float = 1.0
    asr_gain_mismatch_db: float = 0.5
    odo_sigma_xy_per_m: float = 0.02
    odo_sigma_theta_per_m: float = 0.01
    odo_scale_bias: float = 0.03
    odo_yaw_bias_per_m: float = 0.01
    travel_time: float = 5.0
    max_poses: int = 0
    multipath: bool = False
    multipath_walls: int = 4
    multipath_max_wall_distance: float = 4.0
    multipath_spacing: float = 0.2
    family: str = ""

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise ConfigError(f"scene must be one of {SCENES}, got {self.scene!r}")
        if self.pose_spacing <= 0 or self.scatterer_spacing <= 0:
            raise ConfigError("pose_spacing and scatterer_spacing must be positive")
        if self.max_poses < 0:
            raise ConfigError(f"max_poses must be >= 0 (0 = all), got {self.max_poses}")
        if self.multipath_walls < 0 or self.multipath_max_wall_distance <= 0 or self.multipath_spacing <= 0:
            raise ConfigError("multipath_walls >= 0, multipath_max_wall_distance > 0 and multipath_spacing > 0 required")


def _scene_and_poses(cfg: HallwaySimConfig) -> tuple[HallwayScene, np.ndarray]:
    if cfg.scene == "office":
        return office_scene(tuple(cfg.reflector_xy), cfg.radar.wavelength), np.asarray([cfg.office_pose], float)
    return hallway_scene(), hallway_poses(spacing=cfg.pose_spacing)


def _fluctuation(swerling: np.ndarray, n_scans: int, n_steps: int, rng: np.random.Generator) -> np.ndarray:
    """RCS factors ``(n_scans * n_steps, Q)`` by each scatterer's Swerling case."""
    q = len(swerling)
    out = np.ones((n_scans * n_steps, q))
    for case in Swerling:
        cols = np.nonzero(swerling == case.value)[0]
        if len(cols) == 0 or case.dof == 0:
            continue
        if case.per_cycle:
            out[:, cols] = swerling_factor(case, (n_scans * n_steps, len(cols)), rng)
        else:
            per_rev = swerling_factor(case, (n_scans, 1, len(cols)), rng)
            out[:, cols] = np.broadcast_to(per_rev, (n_scans, n_steps, len(cols))).reshape(-1, len(cols))
    return out


def _simulate_pose(
    scat: dict, pose: np.ndarray, cfg: HallwaySimConfig, rng: np.random.Generator
) -> list[dict[str, np.ndarray]]:
    sc, model = cfg.scanner, cfg.radar
    n_steps, n_scans = int(sc.steps_per_rev), int(sc.scans_per_pose)
    n_cyc = n_steps * n_scans
    step = np.tile(np.arange(n_steps), n_scans)
    scan = np.repeat(np.arange(n_scans), n_steps)
    beta = step * sc.step_angle
    q, z, nrm = scat["xy"], scat["z"], scat["normal"]
    is_point = np.all(nrm == 0, axis=1)
    fluct_asr = _fluctuation(scat["swerling"], n_scans, n_steps, rng)
    out = []
    for rig in (RIG_LATERATION, RIG_ASR):
        for sensor in (0, 1):
            xy, bore = sensor_geometry(pose, beta, rig, sensor, sc)
            extra_db = 0.0
            if rig == RIG_ASR and sensor == 1:
                bore = bore + np.radians(cfg.asr_boresight_error_deg)
                extra_db = cfg.asr_gain_mismatch_db
            fl = fluct_asr if rig == RIG_ASR else _fluctuation(scat["swerling"], n_scans, n_steps, rng)
            d = q[None, :, :] - xy[:, None, :]
            rh = np.hypot(d[..., 0], d[..., 1])
            r = np.sqrt(rh**2 + z[None, :] ** 2)
            theta = np.arctan2(d[..., 1], d[..., 0]) - bore[:, None]
            cos_inc = np.where(is_point[None, :], 1.0, np.abs(d[..., 0] * nrm[None, :, 0] + d[..., 1] * nrm[None, :, 1]) / np.maximum(rh, 1e-9))
            rcs = scat["rcs_db"][None, :] + 10.0 * scat["exponent"][None, :] * np.log10(np.maximum(cos_inc, 1e-6))
            elev_db = 2.0 * model.beam.gain_db(np.arctan2(z[None, :], rh))  # same pattern in elevation
            snr_db = model.snr_db(rcs, r, theta) + elev_db + extra_db
            power = 10.0 ** (snr_db / 10.0) * fl
            keep = power > 10.0 ** ((model.detect_snr_db - 20.0) / 10.0)
            ci, qi = np.nonzero(keep)
            det = model.detect(ci, r[ci, qi], power[ci, qi], scat["label"][qi], n_cyc, rng)
            c = det["cycle"]
            out.append(
                {
                    "scan": scan[c],
                    "step": step[c],
                    "cycle": c,
                    "beta": beta[c],
                    "rig": np.full(len(c), rig),
                    "sensor": np.full(len(c), sensor),
                    "range": det["range"],
                    "power_db": det["power_db"],
                    "label": det["label"],
                }
            )
    return out


def _with_images(scat: dict, pose: np.ndarray, scene: HallwayScene, cfg: HallwaySimConfig, label: int) -> dict:
    """Add the double-reflection images of the visible scatterers ``scat`` across the ``multipath_walls`` nearest
    occluding walls at least 1 m long within ``multipath_max_wall_distance`` of the pose (see the module
    docstring). Scatterers are thinned to about ``multipath_spacing`` (their RCS scaled up to keep the power)."""
    from frontends.scanners.scene import distance_to_segments

    keep_mat = [bool(scene.materials[m].get("occludes", True)) for m in scene.segment_materials]
    seg = scene.segments_xy[np.asarray(keep_mat, dtype=bool)]
    mats = [m for m, k in zip(scene.segment_materials, keep_mat) if k]
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    dist = np.array([distance_to_segments(pose[None, :2], s[None])[0] for s in seg])  # per wall (a few dozen)
    cand = np.nonzero((length >= 1.0) & (dist <= cfg.multipath_max_wall_distance))[0]
    cand = cand[np.argsort(dist[cand])][: cfg.multipath_walls]
    thin = max(1, int(round(cfg.multipath_spacing / cfg.scatterer_spacing)))
    sub = {key: v[::thin] for key, v in scat.items()}
    sub["rcs_db"] = sub["rcs_db"] + 10.0 * np.log10(thin)
    parts = [scat]
    o = pose[:2]
    for i in cand:
        a, b = seg[i, :2], seg[i, 2:]
        t = (b - a) / np.hypot(*(b - a))
        n = np.array([-t[1], t[0]])
        side_o = np.dot(o - a, n)
        q = sub["xy"]
        side_q = (q - a) @ n
        img = q - 2.0 * side_q[:, None] * n[None, :]
        # the line from the pose to the image must cross the wall inside the segment, the scatterer on our side
        denom = (img - o) @ n
        with np.errstate(divide="ignore", invalid="ignore"):  # a scatterer on the wall line: no image (NaN, dropped)
            lam = -side_o / denom
            hit = o[None, :] + lam[:, None] * (img - o)
            u = (hit - a) @ t
        ok = (np.sign(side_q) == np.sign(side_o)) & (lam > 0) & (lam < 1) & (u >= 0) & (u <= np.hypot(*(b - a)))
        if not np.any(ok):
            continue
        nrm = sub["normal"][ok]
        nrm_img = nrm - 2.0 * (nrm @ n)[:, None] * n[None, :]
        loss = float(scene.materials[mats[i]].get("bounce_loss_db", 1.0 if mats[i] == "metal" else 6.0))
        parts.append({
            "xy": img[ok],
            "z": sub["z"][ok],
            "normal": nrm_img,
            "rcs_db": sub["rcs_db"][ok] - 2.0 * loss,
            "exponent": sub["exponent"][ok],
            "swerling": sub["swerling"][ok],
            "label": np.full(int(ok.sum()), label, dtype=np.int64),
        })
    return {key: np.concatenate([p[key] for p in parts]) for key in scat}


def simulate_family_log(name: str, seed: int, max_poses: int = 0, scans_per_pose: int = 2,
                        progress: bool = False) -> HallwayLog:
    """A log of scene family ``name`` (``frontends.scanners.families``) for ``seed``: its scene and poses, its
    physics switches, and sensor 1's boresight error (uniform ±3°) and gain mismatch (uniform ±2 dB) drawn from the
    seed. Labelled simulated with the seed and the family in meta.yaml."""
    from dataclasses import replace

    from frontends.scanners.families import family, family_scene
    from frontends.scanners.radar import BeamPattern

    fam = family(name)
    scene, poses = family_scene(name, seed)
    if max_poses:
        poses = poses[:max_poses]
    rng = np.random.default_rng([20_000 + seed, zlib.crc32(name.encode())])  # errors differ by family and seed
    base = HallwaySimConfig()
    cfg = HallwaySimConfig(
        scene="hallway" if fam.kind == "hallway" else "office",
        seed=seed,
        radar=replace(base.radar, beam=BeamPattern(base.radar.beam.beamwidth_deg, fam.beam_floor_db)),
        scanner=replace(base.scanner, scans_per_pose=scans_per_pose),
        asr_boresight_error_deg=float(np.round(rng.uniform(-3.0, 3.0), 2)),
        asr_gain_mismatch_db=float(np.round(rng.uniform(-2.0, 2.0), 2)),
        multipath=fam.multipath,
        scatterer_spacing=0.08,
        family=name,
    )
    return simulate_scene_log(scene, poses, cfg, progress)


def _odometry(gt: np.ndarray, cfg: HallwaySimConfig, rng: np.random.Generator) -> np.ndarray:
    """Dead reckoning from the true relative motions with a scale bias, a yaw bias per metre and noise."""
    odo = [gt[0]]
    for k in range(1, len(gt)):
        delta = se2.between(gt[k - 1], gt[k])
        dist = float(np.hypot(delta[0], delta[1]))
        noisy = np.array(
            [
                delta[0] * (1.0 + cfg.odo_scale_bias) + rng.normal() * cfg.odo_sigma_xy_per_m * dist,
                delta[1] + rng.normal() * cfg.odo_sigma_xy_per_m * dist,
                delta[2] + cfg.odo_yaw_bias_per_m * dist + rng.normal() * cfg.odo_sigma_theta_per_m * dist,
            ]
        )
        odo.append(se2.compose(odo[-1], noisy))
    return np.asarray(odo)


def simulate_hallway_log(cfg: HallwaySimConfig, progress: bool = False) -> HallwayLog:
    """Simulate a whole log (measurements, labels, ground truth, drifting odometry, scene) for ``cfg``."""
    scene, poses = _scene_and_poses(cfg)
    if cfg.max_poses:
        poses = poses[: cfg.max_poses]
    return simulate_scene_log(scene, poses, cfg, progress)


def simulate_scene_log(
    scene: HallwayScene, poses_xyt: np.ndarray, cfg: HallwaySimConfig, progress: bool = False
) -> HallwayLog:
    """Simulate both rigs at the known ``poses_xyt (N,3)`` in any ``scene`` (``cfg.scene`` is only recorded);
    a tqdm bar over the poses when ``progress``."""
    rng = np.random.default_rng(cfg.seed)
    poses = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
    scat_all = sample_scatterers(scene, cfg.scatterer_spacing)
    sc = cfg.scanner
    pose_period = sc.scans_per_pose * sc.steps_per_rev * sc.step_period + cfg.travel_time
    parts = []
    iterator = enumerate(poses)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, total=len(poses), desc="hallway", unit="pose", leave=False)
    occluders = scene.occluding_segments_xy
    mp_label = len(scene.object_names)
    for k, pose in iterator:
        vis = visible_from(pose[:2], scat_all["xy"], occluders)
        scat = {key: v[vis] for key, v in scat_all.items()}
        if cfg.multipath:
            scat = _with_images(scat, pose, scene, cfg, mp_label)
        for part in _simulate_pose(scat, pose, cfg, rng):
            part["pose"] = np.full(len(part["range"]), k)
            part["t"] = k * pose_period + (part["scan"] * sc.steps_per_rev + part["step"]) * sc.step_period
            parts.append(part)
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.lexsort((cat["sensor"], cat["rig"], cat["step"], cat["scan"], cat["pose"]))
    cols = {c: cat[c][order] for c in MEASUREMENT_COLUMNS}
    names = np.array(scene.object_names + ("multipath",), dtype=str)
    stamps = np.arange(len(poses)) * pose_period
    meta_extra = {
        "simulated": {
            "seed": int(cfg.seed),
            "scene": scene.name,
            "generator": "fgslam simulate hallway",
            "config": to_dict(cfg),
        }
    }
    return HallwayLog(
        columns=cols,
        sensor=cfg.radar.to_mapping(),
        scanner=sc,
        groundtruth=Trajectory(stamps, poses),
        odometry=Trajectory(stamps, _odometry(poses, cfg, rng)),
        labels=names[cat["label"][order]],
        scene=scene,
        meta_extra=meta_extra,
    )


# ---------------------------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output log directory (fgslam-hallway-log/1)")
    p.add_argument("--seed", type=int, default=1, help="random seed (recorded in meta.yaml)")
    p.add_argument("--scene", choices=SCENES, default="hallway", help="hallway (paper Fig. 7) or office")
    p.add_argument("--config", default=None, help="YAML with HallwaySimConfig overrides (not with --family)")
    p.add_argument("--family", default=None, help="a named scene family (frontends.scanners.families) instead of --scene")
    p.add_argument("--force", action="store_true", help="overwrite an existing log directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.family:
        if args.config:
            raise ConfigError("--family takes no --config: the family fixes the scene, poses and physics")
        from frontends.scanners.families import family

        family(args.family)  # an unknown name fails before anything is written
        out = prepare_output_dir(args.out, force=args.force)
        log = simulate_family_log(args.family, args.seed, progress=not args.quiet)
        write_hallway_log(out, log)
        print(f"simulated family {args.family} (seed {args.seed}): {log.n_poses} poses, {log.n_rows} range peaks -> {out}")
        return 0
    data = load_yaml(args.config) if args.config else {}
    data = {**data, "scene": args.scene, "seed": args.seed}
    cfg = from_dict(HallwaySimConfig, data, where="hallway simulation config")
    out = prepare_output_dir(args.out, force=args.force)
    log = simulate_hallway_log(cfg, progress=not args.quiet)
    write_hallway_log(out, log)
    print(f"simulated {cfg.scene} (seed {cfg.seed}): {log.n_poses} poses, {log.n_rows} range peaks -> {getattr(args, 'out_final', out)}")
    return 0
