"""Why STMR weighting changes the heading error (simulated tunnels only): one revision pass, weights varied.

    PYTHONPATH=$PWD python benchmarks/bench_multipath_heading.py --runs default:0 parking:3000 \
        --out benchmarks/results/multipath_heading.md

Per log (``frontends.sim.tunnel`` family and seed, 50 m straight): pass 1 is plain CSM (rail + odometry,
``fgslam.slam.tunnel.replay_log``); the detections are classified on its poses (``MultipathConfig()``, STMR,
Doppler evidence as the revision has it); then one more replay per weighting:

- ``csm``: every weight 1 (pass 1 itself);
- ``stmr``: the classifier's weights (``reliable_false`` keep their Gaussian weight < 1);
- ``stmr binary``: the same classes, every detection not classified ``false`` at weight 1 (is it the weight
  scale of the rescued detections or the removed detections?);
- ``labels``: oracle, weight 1 for the real static detections (labels.csv), 0 for the rest;
- ``labels, no cars`` / ``labels, no pillars``: the oracle without the car bodies / the pillars (do their
  returns, which are real, set the heading?);
- ``labels + mirrors``: the oracle plus the wall-mirror images (a mirror image is a virtual scatterer fixed in the
  world, twice as far as the wall: does it carry heading information the revision throws away?).

Metrics from ``fgslam.drivers.tunnel.radar_metrics``: Error_X (m), RMSE_Y (mm), RMSE_θ (mrad); plus the share of the
total weight on cars, pillars, fixtures, walls and false detections. One pass only (``fgslam run --frontend
stmr-csm`` iterates up to ``max_passes``), so the stmr row is not the CLI's number.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam.multipath import MultipathRunConfig, doppler_track, shadow_mask_of_log
from fgslam.slam.tunnel import FrontendKind, TunnelSlamConfig, replay_log
from frontends.multipath import DetectionClass, MultipathConfig, classify_detections
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import family_config, simulate_tunnel


def weightings(sim, cls) -> dict[str, np.ndarray]:
    lab = sim.labels
    real = lab.klass == "true"
    kind = np.asarray(sim.scene.kind_of(lab.scatterer), dtype=object)
    return {
        "stmr": cls.weight,
        "stmr binary": (cls.classes != DetectionClass.FALSE).astype(float),
        "labels": real.astype(float),
        "labels, no cars": (real & (kind != "car")).astype(float),
        "labels, no pillars": (real & (kind != "pillar")).astype(float),
        "labels + mirrors": (real | (lab.klass == "mirror")).astype(float),
    }


def run(family: str, seed: int, length: float, only: list[str] | None = None) -> list[dict]:
    sim = simulate_tunnel(family_config(family, seed, "straight", length=length))
    log = sim.log
    model = RadarSensorModel.from_meta(log.sensor)
    run_cfg = MultipathRunConfig()
    pipe = TunnelSlamConfig()
    t0 = time.process_time()
    p1 = replay_log(log, pipe)
    rows = [{"weights": "csm", **radar_metrics(p1.trajectory, log.groundtruth, log.rail.direction, rail=log.rail),
             "cpu_s": time.process_time() - t0}]
    track = doppler_track(log, run_cfg.doppler, model, use=~shadow_mask_of_log(log, model, run_cfg.pipeline))
    cls = classify_detections(log.scan, log.range, log.azimuth, log.rcs, p1.trajectory.poses_xyt, log.mount_xyt,
                              model, MultipathConfig(), doppler_inlier=track.inlier,
                              track_direction=log.rail.direction, rail=log.rail)
    kind = np.asarray(sim.scene.kind_of(sim.labels.scatterer), dtype=object)
    real = sim.labels.klass == "true"
    for name, w in weightings(sim, cls).items():
        if only and name not in only:
            continue
        t0 = time.process_time()
        res = replay_log(log, TunnelSlamConfig(frontend=FrontendKind.STMR_CSM), weights=w)
        m = radar_metrics(res.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
        tot = max(float(w.sum()), 1e-9)
        share = {k: float(w[real & (kind == k)].sum() / tot) for k in ("car", "pillar", "fixture", "wall")}
        share["false"] = float(w[~real].sum() / tot)
        rows.append({"weights": name, **m, "cpu_s": time.process_time() - t0, "share": share,
                     "odometry_scale": res.odometry_scale})
        print(family, seed, name, f"X {m['error_x']:.3f} Y {m['rmse_y'] * 1e3:.2f} th {m['rmse_theta'] * 1e3:.3f}",
              share, flush=True)
    rows[0]["odometry_scale"] = p1.odometry_scale
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=["default:0", "parking:3000"], metavar="FAMILY:SEED")
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--variants", nargs="*", default=None, help="only these weightings (default: all)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/multipath_heading.md"))
    args = ap.parse_args()
    lines = ["| log | weights | Error_X (m) | RMSE_Y (mm) | RMSE_θ (mrad) | odometry scale | weight on cars / pillars / "
             "fixtures / walls / false |", "|---|---|---|---|---|---|---|"]
    for spec in args.runs:
        fam, seed = spec.split(":")
        for r in run(fam, int(seed), args.length, args.variants):
            s = r.get("share")
            sh = " / ".join(f"{s[k]:.3f}" for k in ("car", "pillar", "fixture", "wall", "false")) if s else "-"
            lines.append(f"| {fam} {seed} | {r['weights']} | {r['error_x']:.3f} | {r['rmse_y'] * 1e3:.2f} | "
                         f"{r['rmse_theta'] * 1e3:.3f} | {r['odometry_scale']:.4f} | {sh} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
