"""Along-track drift of the tunnel csm front-end (rail + odometry) on simulated tunnels, against ground truth.

Per run: Error_X (m and % of the distance), the along-track bias of the scan-to-submap factors (least-squares
slope of the factor's along-track error against its true baseline, in % of the baseline; factors not flagged
degenerate along the track), the encoder scale the graph ends with against the true one, and the share of the
detections the two matching gates ignore. Variants (``VARIANTS``): ``before`` (follower filter off), ``after`` /
``norays`` (today's defaults), ``rays`` / ``rays-correct`` (the ray-offset filter on, leaving out / moving the offset
returns), ``doppler`` / ``doppler-unbiased`` (Doppler ego-velocity factors, the plain or the unbiased Doppler fit),
``rays-doppler`` (both; ``rays-doppler-unbiased`` with the unbiased Doppler fit), ``preset`` (the long-tunnel
preset ``benchmarks/presets/tunnel_long.yaml``, equal to ``rays-doppler``), ``scaled`` / ``rays-scaled`` /
``preset-scaled`` (the same with ``matching.scaled_dead_reckoning``: the gates compare scans with the scaled
encoder), ``circle`` / ``circle-correct`` / ``circle-centre`` (the ray-offset filter with the circle fit,
``RayOffsetFit.CIRCLE``, actions ignore / correct / centre-or-ignore), ``split`` / ``split-sparse`` (the matcher's
member-error split in every submap match / while the run's mean detections per scan is below 19.3), ``slip`` /
``noslip`` (the encoder slip gate, ``odometry.slip``, on / off; on is the default since section 13; every row scores
the flags against the simulated slips: precision / recall of the slip steps), ``polar`` / ``clip`` / ``polar-doppler``
(``matching.polar_mean``, ``matching.coverage_clip``, polar + Doppler factors; section 14; every row also scores the
factors' conditional along-track bias and heading error), ``--set dotted.path=JSON`` overrides on top of every variant, and
optional ground-truth oracles that zero the weights of one simulated class (diagnosis only: ``--oracle wall`` etc.;
labels never reach the pipeline otherwise); ``--oracle-scale`` (diagnosis) makes the encoder exact and pins its
scale, so the factor bias is the matches' own, without the feedback of a biased scale through the predictions and
the submaps; ``--flag-shares`` (diagnosis) scores the share of each simulated class the ray-offset filter acts on;
``--member-terms`` (diagnosis, label-free quantities) the submap member terms of the accepted matches and the
detections per scan; ``--sim-ablation noyaw|noaz|nonoise`` (diagnosis, section 15) simulates without the robot's yaw
wobble, the azimuth noise, or all detection noise; variants ``clip-any`` / ``polar-clip-any`` (section 15).
Each row also records the largest along-track error anywhere on the run and the error at each fifth
of the path (an end error near zero can hide a crossing).

  PYTHONPATH=$PWD python benchmarks/bench_tunnel_drift.py --runs default:0,1,2 --length 200 --json /tmp/drift/r.json

(The 200 m rows of benchmarks/results/tunnel_drift.md ran with a ``--scale-freeze 50`` option that froze the one
encoder scale after 50 m; the piecewise scale replaced that option, so a re-run uses today's defaults.)

All results are simulated (frontends/sim/tunnel.py); each row names its family and seed.
"""

from __future__ import annotations

import argparse
import enum
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.backend import EdgeKind
from fgslam.config import from_dict, load_yaml
from fgslam.drivers.tunnel import radar_metrics
from fgslam.types import Trajectory
from fgslam.slam.local_map import MatchWiring
from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
from frontends.csm import CorrelativeScanMatcher
from frontends.doppler import DopplerConfig
from frontends.rayoffset import RayOffsetAction, RayOffsetFilter, RayOffsetFit
from frontends.sim.tunnel import default_config, family_config, simulate_tunnel


VARIANTS = {
    "before": "follower filter off (the matching before the follower filter)",
    "after": "the defaults of this branch",
    "doppler": "defaults + Doppler ego-velocity factors (use_doppler), the plain weighted Doppler fit",
    "doppler-unbiased": "defaults + Doppler factors, the Doppler fit with DopplerConfig.unbiased_fit",
    "rays": "defaults + the ray-offset filter (frontends.rayoffset) on, action ignore",
    "rays-correct": "defaults + the ray-offset filter on, action correct",
    "norays": "defaults with the ray-offset filter off",
    "rays-doppler": "defaults + the ray-offset filter (ignore) + Doppler factors (plain fit)",
    "rays-doppler-unbiased": "rays-doppler with DopplerConfig.unbiased_fit",
    "scaled": "defaults + matching.scaled_dead_reckoning (the gates compare scans with the scaled encoder)",
    "rays-scaled": "rays + matching.scaled_dead_reckoning",
    "preset-scaled": "the preset + matching.scaled_dead_reckoning",
    "preset": "the long-tunnel preset benchmarks/presets/tunnel_long.yaml (= rays-doppler)",
    "circle": "defaults + the ray-offset filter on with the circle fit (RayOffsetFit.CIRCLE), action ignore",
    "circle-correct": "the ray-offset filter on with the circle fit, action correct",
    "circle-centre": "the ray-offset filter on with the circle fit, action centre-or-ignore (e < 0 moved to the "
                     "centre, e > 0 left out)",
    "split": "defaults + the matcher's member-error split (matching.matcher.separate_member_error) everywhere",
    "split-sparse": "defaults + the split while the mean detections per scan so far is below 19.3 "
                    "(matching.member_split_below_detections, section 12)",
    "slip": "defaults with the encoder slip gate on (odometry.slip.enabled: encoder against Doppler, section 13; "
            "the default since section 13)",
    "noslip": "defaults with the encoder slip gate off (the defaults before section 13)",
    "polar": "defaults + matching.polar_mean (the matching's points at r·exp(σ_a²/2), section 14)",
    "clip": "defaults + matching.coverage_clip (a submap match scores only the scan points every member saw, "
            "section 14)",
    "polar-doppler": "polar + Doppler ego-velocity factors (use_doppler)",
    "clip-any": "defaults + matching.coverage_clip with coverage_any_member (a submap match leaves out only the scan "
                "points no member saw, section 15)",
    "polar-clip-any": "polar + clip-any (section 15)",
}
PRESET = Path(__file__).resolve().parent / "presets" / "tunnel_long.yaml"


def variant_config(name: str) -> tuple[TunnelSlamConfig, DopplerConfig | None]:
    cfg = TunnelSlamConfig()
    doppler = None
    if name == "before":
        cfg = replace(cfg, matching=replace(cfg.matching, follower=replace(cfg.matching.follower, enabled=False)))
    elif name in ("doppler", "doppler-unbiased"):
        cfg = replace(cfg, use_doppler=True)
        doppler = DopplerConfig(unbiased_fit=name == "doppler-unbiased")
    elif name in ("rays-doppler", "rays-doppler-unbiased"):
        cfg = replace(cfg, use_doppler=True, matching=replace(cfg.matching, ray_offset=replace(
            cfg.matching.ray_offset, enabled=True)))
        doppler = DopplerConfig(unbiased_fit=name == "rays-doppler-unbiased")
    elif name in ("rays", "rays-correct", "norays"):
        action = RayOffsetAction.CORRECT if name == "rays-correct" else RayOffsetAction.IGNORE
        cfg = replace(cfg, matching=replace(cfg.matching, ray_offset=replace(
            cfg.matching.ray_offset, enabled=name != "norays", action=action)))
    elif name == "preset-scaled":
        cfg, doppler = from_dict(TunnelSlamConfig, load_yaml(PRESET), str(PRESET)), DopplerConfig()
        cfg = replace(cfg, matching=replace(cfg.matching, scaled_dead_reckoning=True))
    elif name in ("scaled", "rays-scaled"):
        cfg = replace(cfg, matching=replace(cfg.matching, scaled_dead_reckoning=True, ray_offset=replace(
            cfg.matching.ray_offset, enabled=name == "rays-scaled")))
    elif name in ("circle", "circle-correct", "circle-centre"):
        action = {"circle": RayOffsetAction.IGNORE, "circle-correct": RayOffsetAction.CORRECT,
                  "circle-centre": RayOffsetAction.CENTRE_OR_IGNORE}[name]
        cfg = replace(cfg, matching=replace(cfg.matching, ray_offset=replace(
            cfg.matching.ray_offset, enabled=True, fit=RayOffsetFit.CIRCLE, action=action)))
    elif name == "split":
        cfg = replace(cfg, matching=replace(cfg.matching, matcher=replace(cfg.matching.matcher,
                                                                          separate_member_error=True)))
    elif name == "split-sparse":
        cfg = replace(cfg, matching=replace(cfg.matching, member_split_below_detections=19.3))
    elif name in ("slip", "noslip"):
        cfg = replace(cfg, odometry=replace(cfg.odometry, slip=replace(cfg.odometry.slip, enabled=name == "slip")))
    elif name in ("polar", "clip", "polar-doppler", "clip-any", "polar-clip-any"):
        m = replace(cfg.matching, polar_mean=name.startswith("polar"), coverage_clip="clip" in name,
                    coverage_any_member=name.endswith("clip-any"))
        cfg = replace(cfg, matching=m, use_doppler=name == "polar-doppler")
    elif name == "preset":
        cfg, doppler = from_dict(TunnelSlamConfig, load_yaml(PRESET), str(PRESET)), DopplerConfig()
    elif name != "after":
        raise SystemExit(f"unknown variant {name!r} (one of {', '.join(VARIANTS)})")
    return cfg, doppler


def with_settings(cfg, settings: list[str]):
    """``cfg`` with dotted overrides applied, e.g. ``matching.ray_offset.min_observations=10`` (values as JSON; an
    enum field takes its value's string, e.g. ``matching.ray_offset.fit='"circle"'``)."""
    for item in settings:
        path, value = item.split("=", 1)
        keys = path.split(".")

        def put(obj, keys):
            if len(keys) == 1:
                v, current = json.loads(value), getattr(obj, keys[0])
                return replace(obj, **{keys[0]: type(current)(v) if isinstance(current, enum.Enum) else v})
            return replace(obj, **{keys[0]: put(getattr(obj, keys[0]), keys[1:])})

        cfg = put(cfg, keys)
    return cfg


def detection_categories(sim) -> np.ndarray:
    """Ground-truth category of every detection: the scatterer kind of true returns, else the false class."""
    kinds = np.array(sim.scene.kind_of(np.arange(len(sim.scene.kind))))
    lab = sim.labels
    return np.where(lab.klass == "true", kinds[np.maximum(lab.scatterer, 0)], lab.klass)


def factor_bias(res, gt_xyt: np.ndarray) -> dict:
    """Along-track error of the non-degenerate scan-to-submap factors against the true relative poses.

    ``slope_pct``: the measured x error's least-squares slope against the true baseline (% of the baseline; the
    figure of sections 1-13). ``conditional_slope_pct``: the same for the x error *given the true lateral offset and
    heading* (``e_x − Σ_x,yθ Σ_yθ,yθ⁻¹ e_yθ``, each factor weighted by that conditional information): the rail pins
    y and θ close to the truth, and the matches' x and θ are strongly correlated (a side-looking scan rotated by δθ
    moves the points abeam along the track by ~h·δθ), so this, not ``slope_pct``, is what the graph's encoder scale
    follows (section 14). ``theta_mrad``: the mean relative-heading error of those factors; ``heading_part_m``: the
    mean x shift ``−Σ_xθ/Σ_θθ · e_θ`` that conditioning on the true heading applies (m per factor): the part of the
    marginal x error that is the heading error seen through the x–θ correlation."""
    err, base, cond, info, theta, part = [], [], [], [], [], []
    for e in res.backend.edges:
        if e.kind is EdgeKind.BETWEEN and math.sqrt(e.covariance[0, 0]) < 1.0:
            truth = se2.between(gt_xyt[e.i], gt_xyt[e.j])
            d = np.asarray(e.measured_xyt, dtype=float) - truth
            d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi
            C = np.asarray(e.covariance, dtype=float)
            K = C[0, 1:] @ np.linalg.inv(C[1:, 1:])
            err.append(d[0])
            base.append(truth[0])
            cond.append(d[0] - K @ d[1:])
            info.append(1.0 / (C[0, 0] - K @ C[1:, 0]))
            theta.append(d[2])
            part.append(-K[1] * d[2])
    err, base, cond, info = np.array(err), np.array(base), np.array(cond), np.array(info)
    if len(err) == 0:
        return {"n": 0, "slope_pct": float("nan"), "rms_m": float("nan"), "conditional_slope_pct": float("nan"),
                "theta_mrad": float("nan"), "heading_part_m": float("nan")}
    return {"n": int(len(err)), "slope_pct": 100 * float(err @ base / (base @ base)),
            "rms_m": float(np.sqrt(np.mean(err**2))),
            "conditional_slope_pct": 100 * float((info * cond) @ base / ((info * base) @ base)),
            "theta_mrad": 1e3 * float(np.mean(theta)), "heading_part_m": float(np.mean(part))}


def along_track_error(est_xyt: np.ndarray, gt_xyt: np.ndarray) -> np.ndarray:
    """Signed along-track position error ``(N,)`` of every scan (straight runs: along the start-to-end direction of
    the ground truth; positive = ahead of the truth), so a run whose error crosses zero before the end shows."""
    u = gt_xyt[-1, :2] - gt_xyt[0, :2]
    u = u / np.linalg.norm(u)
    return (est_xyt[:, :2] - gt_xyt[:, :2]) @ u


def rescaled_odometry(odo_xyt: np.ndarray, scale: float) -> np.ndarray:
    """Dead-reckoning poses ``(N,3)`` whose increments are those of ``odo_xyt`` with the translation times
    ``scale`` (the oracle-scale diagnosis: an encoder without its scale error)."""
    inc = se2.between(odo_xyt[:-1], odo_xyt[1:])
    inc[:, :2] *= scale
    out = np.empty_like(odo_xyt)
    out[0] = odo_xyt[0]
    for k in range(len(inc)):
        out[k + 1] = se2.compose(out[k], inc[k])
    return out


def slip_truth(sim, log, spf: int) -> np.ndarray:
    """Ground truth (evaluation only) of the encoder's slip per keyframe step ``k − spf -> k`` (keys ``spf, 2·spf,
    ...``): the distance ``(N_steps,)`` in m the encoder lost in the step, i.e. what an encoder without slip
    (``(1 + scale_error)`` × the true along-track motion, with the simulated clock offset) would have read minus
    what it read."""
    enc = sim.config.encoder
    gt = log.groundtruth
    s_true = log.rail.locate(gt.positions_xy)[2]  # arc length along the rail (the sway is not encoder motion)
    if enc.time_offset_s:
        s_true = np.interp(gt.stamps - enc.time_offset_s, gt.stamps, s_true)
    s_meas = log.rail.locate(log.odometry.positions_xy)[2]
    keys = np.arange(0, log.n_scans, spf)
    return (1.0 + enc.scale_error) * np.diff(s_true[keys]) - np.diff(s_meas[keys])


def slip_scores(lost: np.ndarray, flagged_keys: np.ndarray, spf: int, min_lost_m: float = 0.01) -> dict:
    """Detection of the slip steps: a step is a true slip when the encoder lost more than ``min_lost_m`` in it;
    precision / recall over steps, and the lost distance of the true slip steps and its share in flagged ones."""
    flagged = np.zeros(len(lost), dtype=bool)
    idx = np.asarray(flagged_keys, dtype=int) // spf - 1
    flagged[idx[(idx >= 0) & (idx < len(lost))]] = True
    true = lost > min_lost_m
    hit = int((flagged & true).sum())
    return {"true_steps": int(true.sum()), "flagged_steps": int(flagged.sum()), "hits": hit,
            "precision": hit / flagged.sum() if flagged.any() else float("nan"),
            "recall": hit / true.sum() if true.any() else float("nan"),
            "lost_m": float(lost[true].sum()),
            "lost_share_flagged": float(lost[flagged & true].sum() / lost[true].sum()) if true.any() else float("nan")}


SIM_ABLATIONS = ("noyaw", "noaz", "nonoise")


def ablated(sim_cfg, ablation: str):
    """Diagnosis only (section 15): the simulation without the robot's yaw wobble (``noyaw``: the encoder and the
    rail know no yaw, so the submaps' members sit at headings the truth does not have), without azimuth noise
    (``noaz``) or without range and azimuth noise (``nonoise``); ``+``-joined, "" = as simulated."""
    for a in filter(None, ablation.split("+")):
        if a == "noyaw":
            sim_cfg = replace(sim_cfg, motion=replace(sim_cfg.motion, yaw_amplitude=0.0, yaw_vibration_sigma=0.0))
        elif a in ("noaz", "nonoise"):
            field = "azimuth_sigma_scale" if a == "noaz" else "noise_scale"
            sim_cfg = replace(sim_cfg, detection=replace(sim_cfg.detection, **{field: 1e-6}))
        else:
            raise SystemExit(f"unknown simulation ablation {a!r} (one of {', '.join(SIM_ABLATIONS)})")
    return sim_cfg


def one_run(family: str, seed: int, length: float, variant: str, oracle: str = "", oracle_scale: bool = False,
            pin_scale: bool = True, settings: tuple[str, ...] = (), flag_shares: bool = False,
            member_terms: bool = False, sim_ablation: str = "") -> dict:
    sim_cfg = default_config(seed=seed, length=length) if family == "default" else family_config(family, seed,
                                                                                                   length=length)
    sim_cfg = ablated(sim_cfg, sim_ablation)
    sim = simulate_tunnel(sim_cfg)
    log = sim.log
    weights = None
    if oracle:
        cat = detection_categories(sim)
        weights = np.where(np.isin(cat, oracle.split(",")), 0.0, 1.0)
    cfg, doppler = variant_config(variant)
    cfg = with_settings(cfg, list(settings))
    gt, odo = log.groundtruth.poses_xyt, log.odometry.poses_xyt
    true_scale = float(np.hypot(*(gt[-1, :2] - gt[0, :2])) / se2.between(odo[:-1], odo[1:])[:, 0].sum())
    if oracle_scale:  # diagnosis: the encoder made exact and (pin_scale) its scale variable pinned at 1
        log = replace(log, odometry=Trajectory(log.odometry.stamps, rescaled_odometry(odo, true_scale)))
        if pin_scale:
            cfg = replace(cfg, odometry=replace(cfg.odometry, scale_prior_sigma=1e-5, scale_walk_per_sqrt_m=1e-8))
    offsets = []
    if flag_shares:  # diagnosis: record the offsets the ray-offset filter returns, scan by scan
        plain = RayOffsetFilter.offsets

        def recording(self, *args, **kwargs):
            out = plain(self, *args, **kwargs)
            offsets.append(out.copy())
            return out

        RayOffsetFilter.offsets = recording
    terms, last = [], {}
    if member_terms:  # diagnosis: both member terms of each submap match, recorded when the match becomes a factor
        plain_match, plain_add = CorrelativeScanMatcher.match, MatchWiring.add

        def matching(self, scan, table, *args, **kwargs):
            out = plain_match(self, scan, table, *args, **kwargs)
            last.clear()
            split = table.member_split() if table.member_ids is not None else None
            if split is not None:
                last.update(sd_x=math.sqrt(out.covariance[0, 0]) if not out.degenerate[0] else np.nan, former=table.member_pose_cov()[0, 0],
                            jitter=split[0][0, 0], error=split[1][0, 0])
            return out

        def adding(self, backend, i, j, result, robust=None):
            ok = plain_add(self, backend, i, j, result, robust)
            if ok and last:
                terms.append(dict(last))
            return ok

        CorrelativeScanMatcher.match, MatchWiring.add = matching, adding
    t0 = time.process_time()
    try:
        res = replay_log(log, cfg, weights=weights, doppler=doppler)
    finally:
        if flag_shares:
            RayOffsetFilter.offsets = plain
        if member_terms:
            CorrelativeScanMatcher.match, MatchWiring.add = plain_match, plain_add
    cpu = time.process_time() - t0
    shares = {}
    if flag_shares and offsets:
        off, cat = np.concatenate(offsets), detection_categories(sim)
        for c in np.unique(cat):
            acted = off[cat == c][off[cat == c] != 0]
            shares[str(c)] = {"n": int((cat == c).sum()), "share": float(len(acted) / max((cat == c).sum(), 1)),
                              "median_e_m": float(np.median(acted)) if len(acted) else float("nan")}
    summary = {}
    if member_terms and terms:
        col = {k: np.array([t[k] for t in terms]) for k in terms[0]}
        summary = {"detections_per_scan": len(log.scan) / log.n_scans, "matches": len(terms),
                   "median_sd_x_mm": 1e3 * float(np.nanmedian(col["sd_x"])),  # matches not degenerate along x
                   "median_former_xx_um2": 1e6 * float(np.median(col["former"])),
                   "median_jitter_xx_um2": 1e6 * float(np.median(col["jitter"])),
                   "median_error_xx_um2": 1e6 * float(np.median(col["error"]))}
    m = radar_metrics(res.trajectory, log.groundtruth, rail=log.rail)
    distance = float(np.hypot(*(gt[-1, :2] - gt[0, :2])))
    along = along_track_error(res.trajectory.poses_xyt, gt)
    return {"family": family, "seed": seed, "length": length, "variant": variant, "settings": list(settings),
            "sim_ablation": sim_ablation,
            "oracle": oracle,
            "oracle_scale": oracle_scale,
            "error_x": m["error_x"], "error_x_pct": 100 * m["error_x"] / distance, "rmse_y": m["rmse_y"],
            "scale": res.odometry_scale, "true_scale": true_scale, "factors": factor_bias(res, gt), "cpu_s": cpu,
            "max_abs_along_m": float(np.max(np.abs(along))), "ray_offset_shares": shares, "member_terms": summary,
            "rmse_theta": m["rmse_theta"],
            "slip": slip_scores(slip_truth(sim, log, cfg.scans_per_frame), res.slip_keys, cfg.scans_per_frame),
            "along_at_fifths_m": [float(along[min(int(f * (len(along) - 1)), len(along) - 1)]) for f in
                                  (0.2, 0.4, 0.6, 0.8, 1.0)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="family:seed,seed,... (e.g. default:0,1 wide:1000)")
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--variants", nargs="+", default=["before", "after"])
    ap.add_argument("--oracle", nargs="*", default=[], help="ground-truth ablations (diagnosis): class,class ...")
    ap.add_argument("--oracle-scale", action="store_true",
                    help="diagnosis: the encoder without its scale error and the scale pinned at 1 (the matches "
                         "then see exact predictions and submaps built on an unbiased chain)")
    ap.add_argument("--set", nargs="*", default=[], dest="settings",
                    help="config overrides on top of every variant: dotted.path=JSON-value")
    ap.add_argument("--no-plain", action="store_true", help="with --oracle: only the oracle rows")
    ap.add_argument("--flag-shares", action="store_true",
                    help="diagnosis: per simulated class, the share of detections the ray-offset filter acts on and "
                         "their median offset (labels only score)")
    ap.add_argument("--member-terms", action="store_true",
                    help="diagnosis: per log, the submap member terms of every accepted scan-to-submap match under "
                         "both rules (the matcher's split and the former whole term; medians) and the detections "
                         "per scan (section 12)")
    ap.add_argument("--sim-ablation", default="",
                    help="diagnosis: simulate without noyaw / noaz / nonoise (+-joined), section 15")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = []
    for spec in a.runs:
        family, seeds = spec.split(":")
        for seed in map(int, seeds.split(",")):
            for variant in a.variants:
                for oracle in ([] if a.no_plain and a.oracle else [""]) + list(a.oracle):
                    r = one_run(family, seed, a.length, variant, oracle, a.oracle_scale, settings=tuple(a.settings),
                                flag_shares=a.flag_shares, member_terms=a.member_terms, sim_ablation=a.sim_ablation)
                    rows.append(r)
                    f = r["factors"]
                    print(f"{family:8s} {seed:5d} {a.length:6.0f} m {variant:7s} {a.sim_ablation or '-'} "
                          f"{' '.join(a.settings) or '-'} {oracle or '-':24s} "
                          f"Error_X {r['error_x']:7.3f} m ({r['error_x_pct']:5.2f} %)  factor bias "
                          f"{f['slope_pct']:+6.2f} % (n {f['n']}) conditional {f['conditional_slope_pct']:+6.2f} % theta "
                          f"{f['theta_mrad']:+.2f} mrad  scale {r['scale']:.4f} / true "
                          f"{r['true_scale']:.4f}  max|along| {r['max_abs_along_m']:.3f} m  cpu {r['cpu_s']:.0f} s", flush=True)
                    sl = r["slip"]
                    if sl["true_steps"] or sl["flagged_steps"]:
                        print(f"    slip steps: true {sl['true_steps']} flagged {sl['flagged_steps']} precision "
                              f"{sl['precision']:.2f} recall {sl['recall']:.2f}  lost {sl['lost_m']:.3f} m, "
                              f"{100 * sl['lost_share_flagged']:.0f} % of it in flagged steps", flush=True)
                    if r["member_terms"]:
                        print("    " + "  ".join(f"{k} {v:.4g}" for k, v in r["member_terms"].items()), flush=True)
                    for c, v in r["ray_offset_shares"].items():
                        print(f"    {c:10s} n {v['n']:6d}  acted on {100 * v['share']:5.1f} %  median e "
                              f"{v['median_e_m']:+.3f} m", flush=True)
                    if a.json:
                        with open(a.json, "w") as fh:
                            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
