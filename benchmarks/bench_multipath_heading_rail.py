"""Is RMSE_θ of csm / stmr-csm set by the rail heading prior? The rail's ``heading_sigma`` varied (simulated only).

    PYTHONPATH=$PWD python benchmarks/bench_multipath_heading_rail.py --runs default:0 harsh:4660 \
        --heading-sigmas meta 0.0006 0.06 1.0 --no-rail --json /tmp/kept5/heading_rail.json

Per log (``frontends.sim.tunnel`` family and seed, 50 m straight unless ``--length``; the log in memory as the
simulator returns it) and per rail variant: ``csm`` (plain scan-to-submap CSM, rail + odometry: pass 1 of the
revision) and ``stmr-csm`` (``fgslam.slam.multipath.run_revised`` sharing that pass 1, default classifier), with
the rail's ``heading_sigma`` replaced (``meta`` = the log's own, 0.006 rad in every family; a value of 1 rad is
no heading prior while the lateral prior stays) or the rail left out (``--no-rail``: no lateral prior either;
odometry stays). Columns: Error_X (m), RMSE_Y (mm), RMSE_θ (mrad) of the final pass
(``fgslam.drivers.tunnel.radar_metrics``) and the mean σ_θ (mrad) of the scan-match factors the final pass added
(``covariance_scale × Σ_surface``, recorded by wrapping ``MatchWiring.add``: this is where STMR's weights enter the
backend, through the weighted correlation surface).

Two references per log, from the ground truth alone: **tangent** = RMSE_θ of an estimate whose heading is the
rail tangent at every scan (what a rail prior that pinned the heading would give: the RMS of the true yaw about the
track), and **keyframe floor** = RMSE_θ of the true heading sampled at the keyframe scans and interpolated linearly
in between (the best any keyframed front-end can do: the pipeline interpolates the scans between keyframes).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam import local_map
from fgslam.slam.multipath import Frontend, MultipathRunConfig, run_revised
from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
from fgslam.types import Trajectory
from frontends.sim.tunnel import family_config, simulate_tunnel

_MATCH_SIGMA: list[tuple[float, bool]] = []  # (σ_θ of the factor, θ flagged degenerate) per accepted match
_add = local_map.MatchWiring.add


def _recording_add(self, backend, i, j, result, robust=None):
    ok = _add(self, backend, i, j, result, robust)
    if ok and backend is not None:
        deg = np.asarray(result.degenerate).reshape(-1)
        _MATCH_SIGMA.append((float(np.sqrt(self.covariance_scale * result.covariance[2, 2])),
                             bool(deg[-1]) if deg.size == 3 else bool(np.any(deg))))
    return ok


local_map.MatchWiring.add = _recording_add


def references(log, spf: int) -> dict:
    gt = log.groundtruth
    tangent = gt.poses_xyt.copy()
    seg, u, _, _ = log.rail.locate(gt.positions_xy)
    tangent[:, 2] = log.rail.tangent(seg, u)
    n = len(gt)
    keys = np.unique(np.r_[np.arange(0, n, spf), n - 1])
    floor = gt.poses_xyt.copy()
    floor[:, 2] = np.interp(np.arange(n), keys, np.unwrap(gt.poses_xyt[keys, 2]))
    m_t = radar_metrics(Trajectory(gt.stamps, tangent), gt, log.rail.direction, rail=log.rail)
    m_f = radar_metrics(Trajectory(gt.stamps, floor), gt, log.rail.direction, rail=log.rail)
    return {"tangent_rmse_theta": m_t["rmse_theta"], "keyframe_floor_rmse_theta": m_f["rmse_theta"]}


def match_stats(rec: list[tuple[float, bool]]) -> dict:
    """Accepted matches, the share with θ flagged degenerate (σ_θ = the matcher's ``degenerate_sigma_theta``), the
    median σ_θ of the others and their total heading information Σ 1/σ_θ² (rad⁻²)."""
    s = np.array([x[0] for x in rec]) if rec else np.zeros(0)
    d = np.array([x[1] for x in rec], dtype=bool) if rec else np.zeros(0, dtype=bool)
    ok = s[~d]
    return {"matches": int(len(s)), "theta_degenerate_share": float(d.mean()) if len(d) else None,
            "match_sigma_theta": float(np.median(ok)) if len(ok) else None,
            "match_theta_information": float(np.sum(1.0 / s**2)) if len(s) else 0.0}


def run_variant(log, sigma, use_rail: bool) -> dict:
    if use_rail and sigma != "meta":
        log = replace(log, rail=replace(log.rail, heading_sigma=float(sigma)))
    pipe = replace(TunnelSlamConfig(), use_rail=use_rail)
    cfg = MultipathRunConfig(pipeline=pipe)
    out = {}
    _MATCH_SIGMA.clear()
    first = replay_log(log, pipe)
    out["csm"] = {**radar_metrics(first.trajectory, log.groundtruth, log.rail.direction, rail=log.rail),
                  **match_stats(_MATCH_SIGMA)}
    # run_revised replays each pass; keep only the sigmas of the last pass
    marks: list[int] = []
    orig = local_map.MatchWiring.__init__

    def init(self, *a, **k):
        marks.append(len(_MATCH_SIGMA))
        orig(self, *a, **k)

    local_map.MatchWiring.__init__ = init
    try:
        res = run_revised(log, Frontend.STMR_CSM, cfg, first_pass=first)
    finally:
        local_map.MatchWiring.__init__ = orig
    last = _MATCH_SIGMA[marks[-1]:] if marks else []
    out["stmr-csm"] = {**radar_metrics(res.final.trajectory, log.groundtruth, log.rail.direction, rail=log.rail),
                       **match_stats(last), "passes": res.passes,
                       "weight_share": float(res.history[-1]["points_used"] / max(log.n_detections, 1))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, metavar="FAMILY:SEED")
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--heading-sigmas", nargs="+", default=["meta", "0.0006", "1.0"])
    ap.add_argument("--no-rail", action="store_true", help="also run without the rail prior (odometry stays)")
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args()
    rows = json.loads(args.json.read_text()) if args.json.exists() else []
    done = {(r["family"], r["seed"], r["variant"]) for r in rows}
    spf = TunnelSlamConfig().scans_per_frame
    for item in args.runs:
        fam, seed = item.split(":")
        log = simulate_tunnel(family_config(fam, int(seed), length=args.length)).log
        ref = references(log, spf)
        variants = [(s, True) for s in args.heading_sigmas] + ([("no rail", False)] if args.no_rail else [])
        for sigma, use_rail in variants:
            name = f"heading_sigma {sigma}" if use_rail else "no rail"
            if (fam, int(seed), name) in done:
                continue
            r = {"family": fam, "seed": int(seed), "variant": name, **ref, **run_variant(log, sigma, use_rail)}
            rows.append(r)
            args.json.write_text(json.dumps(rows, indent=1))
            print(f"{fam} {seed} {name}: tangent {1e3 * ref['tangent_rmse_theta']:.3f} floor "
                  f"{1e3 * ref['keyframe_floor_rmse_theta']:.3f} | " + " | ".join(
                      f"{fe} X {r[fe]['error_x']:.3f} Y {1e3 * r[fe]['rmse_y']:.2f} θ {1e3 * r[fe]['rmse_theta']:.3f} "
                      f"σθ {1e3 * (r[fe]['match_sigma_theta'] or np.nan):.3f} deg {r[fe]['theta_degenerate_share']}"
                      f" info {r[fe]['match_theta_information']:.3g}" for fe in ("csm", "stmr-csm")),
                  flush=True)
    print("| log | rail | tangent θ | keyframe floor θ | csm X / Y / θ | stmr-csm X / Y / θ | median match σθ csm → "
          "stmr | θ-degenerate share csm → stmr | Σ 1/σθ² csm → stmr |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c, s = r["csm"], r["stmr-csm"]
        print(f"| {r['family']} {r['seed']} | {r['variant']} | {1e3 * r['tangent_rmse_theta']:.3f} | "
              f"{1e3 * r['keyframe_floor_rmse_theta']:.3f} | {c['error_x']:.3f} / {1e3 * c['rmse_y']:.2f} / "
              f"{1e3 * c['rmse_theta']:.3f} | {s['error_x']:.3f} / {1e3 * s['rmse_y']:.2f} / {1e3 * s['rmse_theta']:.3f}"
              f" | {1e3 * (c['match_sigma_theta'] or np.nan):.3f} → {1e3 * (s['match_sigma_theta'] or np.nan):.3f} | "
              f"{c['theta_degenerate_share'] or 0:.2f} → {s['theta_degenerate_share'] or 0:.2f} | "
              f"{c['match_theta_information']:.3g} → {s['match_theta_information']:.3g} |")


if __name__ == "__main__":
    main()
