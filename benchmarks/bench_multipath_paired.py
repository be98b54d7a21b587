"""Paired comparison of two classifier settings through the stmr-csm pipeline, over several pipeline seeds per log
(simulated tunnels only).

    PYTHONPATH=$PWD python benchmarks/bench_multipath_paired.py --runs harsh:4640,4641 narrow:2640 \
        --pipeline-seeds 0 1 2 --base shadow_max_excess=.inf wall_margin_sigmas=0 \
        --rule shadow_max_excess=3 wall_margin_sigmas=3 --json /tmp/kept5/paired.json

What is random in a stmr-csm run (``fgslam run --frontend stmr-csm``, ``fgslam.slam.multipath.run_revised``): the
wall RANSAC of the classifier (``multipath.seed``) and the RANSAC of the per-scan Doppler ego-velocity fits whose
inliers are the classifier's Doppler-consistency evidence (``doppler.seed``). Nothing else draws a random number:
pass 1 (plain CSM, rail + odometry) is deterministic and the same for every seed and setting, so it is run once
per log and shared (``run_revised(first_pass=...)``). A *pipeline seed* ``s`` sets both seeds to ``s``.

Per log (family and seed of ``frontends.sim.tunnel``, written to ``--logs`` and read back as ``fgslam run`` reads
it) and pipeline seed: one run with the base classifier (``MultipathConfig`` with the ``--base`` fields; default:
the range-excess limit and the noise-scaled wall margin off, as before they were the defaults), one with
``--rule`` on top; the paired difference (rule − base) of Error_X (m), RMSE_Y (mm) and RMSE_θ (mrad) of the final
pass (``fgslam.drivers.tunnel.radar_metrics``). Summary: mean difference per log (over its pipeline seeds), the
mean over logs with a t 95 % interval over the log means (logs are the independent units) and a two-level
bootstrap 95 % interval (logs resampled, then pipeline seeds within each log; 10,000 draws, fixed RNG), and the
control spread (standard deviation of the base setting's metrics over the pipeline seeds of a log: how much a
meaningless change moves one run). Rows are saved after every run, so an interrupted run resumes (``--json``).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from fgslam.drivers.tunnel import radar_metrics
from fgslam.io.radarlog import read_radar_log
from fgslam.slam.multipath import Frontend, MultipathRunConfig, run_revised
from fgslam.slam.tunnel import FrontendKind, replay_log
from frontends.doppler import DopplerConfig
from frontends.multipath import MultipathConfig
from frontends.sim.tunnel import family_config, simulate_tunnel, write_tunnel_simulation

# the split of benchmarks/results/tunnel_families.md (bench_tunnel_families.py: benchmarks do not import each other)
HELD_OUT = ("narrow", "harsh", "stopgo", "curved")

METRICS = (("error_x", 1.0, "Error_X m"), ("rmse_y", 1e3, "RMSE_Y mm"), ("rmse_theta", 1e3, "RMSE_θ mrad"))


def parse_fields(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        out[k] = yaml.safe_load(v)
    return out


def load_log(family: str, seed: int, length: float, logs: Path):
    d = logs / f"{family}_{seed}_{length:g}"
    if not (d / "meta.yaml").exists():
        write_tunnel_simulation(d, simulate_tunnel(family_config(family, seed, "straight", length=length)), force=True)
    return read_radar_log(d)


def run_log(family: str, seed: int, length: float, pseeds: list[int], base: dict, rule: dict, logs: Path,
            rows: list[dict], save) -> None:
    done = {(r["setting"], r["pipeline_seed"]) for r in rows if r["family"] == family and r["seed"] == seed}
    todo = [(name, ps) for ps in pseeds for name in ("base", "rule") if (name, ps) not in done]
    if not todo:
        return
    log = load_log(family, seed, length, logs)
    run0 = MultipathRunConfig()
    t0 = time.process_time()
    p1 = replay_log(log, replace(run0.pipeline, frontend=FrontendKind.CSM), doppler=run0.doppler)
    p1_s = time.process_time() - t0
    for name, ps in todo:
        fields = {**base, **(rule if name == "rule" else {})}
        cfg = replace(run0, multipath=MultipathConfig(**{**fields, "seed": ps}), doppler=replace(DopplerConfig(), seed=ps))
        t0 = time.process_time()
        res = run_revised(log, Frontend.STMR_CSM, cfg, first_pass=p1)
        m = radar_metrics(res.final.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
        row = {"family": family, "seed": seed, "length": length, "setting": name, "pipeline_seed": ps,
               "passes": res.passes, "cpu_s": time.process_time() - t0 + p1_s, **m}
        rows.append(row)
        save()
        print(f"{family} {seed} ps {ps} {name}: X {m['error_x']:.3f} Y {m['rmse_y'] * 1e3:.2f} "
              f"th {m['rmse_theta'] * 1e3:.3f} passes {res.passes} cpu {row['cpu_s']:.0f}s", flush=True)


def paired(rows: list[dict]) -> dict[tuple[str, int], dict[int, dict[str, float]]]:
    """``{(family, seed): {pipeline_seed: {metric: rule − base}}}`` over complete pairs."""
    by = {}
    for r in rows:
        by.setdefault((r["family"], r["seed"]), {}).setdefault(r["pipeline_seed"], {})[r["setting"]] = r
    out = {}
    for key, per in by.items():
        d = {ps: {m: p["rule"][m] - p["base"][m] for m, _, _ in METRICS} for ps, p in per.items()
             if "rule" in p and "base" in p}
        if d:
            out[key] = d
    return out


def t_interval(x: np.ndarray) -> tuple[float, float]:
    from scipy import stats

    if len(x) < 2:
        return float("nan"), float("nan")
    h = stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x))
    return float(np.mean(x) - h), float(np.mean(x) + h)


def bootstrap_interval(per_log: list[np.ndarray], draws: int = 10_000) -> tuple[float, float]:
    """Two-level bootstrap of the mean over logs of the per-log mean: logs resampled, then seeds within a log."""
    rng = np.random.default_rng(12345)
    n = len(per_log)
    means = np.empty(draws)
    for b in range(draws):
        pick = rng.integers(0, n, n)
        means[b] = np.mean([np.mean(rng.choice(per_log[i], len(per_log[i]))) for i in pick])
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def summary(rows: list[dict]) -> str:
    pairs = paired(rows)
    base = {}
    for r in rows:
        if r["setting"] == "base":
            base.setdefault((r["family"], r["seed"]), []).append(r)
    split = lambda fam: "held-out" if fam in HELD_OUT else "tuned-on family"  # noqa: E731
    head = "| log | split | pipeline seeds | " + " | ".join(f"Δ{lab} (rule − base), mean [min, max]" for _, _, lab in METRICS)
    head += " | base spread over seeds (SD) X / Y / θ |"
    lines = [head, "|" + "---|" * (4 + len(METRICS))]
    for key in sorted(pairs):
        d = pairs[key]
        cells = []
        for m, k, _ in METRICS:
            v = np.array([d[ps][m] for ps in sorted(d)]) * k
            cells.append(f"{v.mean():+.3f} [{v.min():+.3f}, {v.max():+.3f}]")
        sd = [np.std([r[m] for r in base[key]], ddof=1) * k if len(base[key]) > 1 else float("nan") for m, k, _ in METRICS]
        lines.append(f"| {key[0]} {key[1]} | {split(key[0])} | {','.join(map(str, sorted(d)))} | " + " | ".join(cells)
                     + f" | {sd[0]:.3f} / {sd[1]:.2f} / {sd[2]:.3f} |")
    groups = {"all held-out": [k for k in pairs if k[0] in HELD_OUT],
              "all tuned-on families": [k for k in pairs if k[0] not in HELD_OUT],
              "all": list(pairs)}
    lines += ["", "| logs | n logs / pairs | " + " | ".join(f"mean Δ{lab} [t 95 %] [bootstrap 95 %]" for _, _, lab in METRICS)
              + " | logs with mean Δ > 0 (X / Y / θ) |", "|" + "---|" * (3 + len(METRICS))]
    for name, keys in groups.items():
        if not keys:
            continue
        cells, worse = [], []
        for m, k, _ in METRICS:
            per_log = [np.array([pairs[key][ps][m] for ps in pairs[key]]) * k for key in keys]
            lm = np.array([v.mean() for v in per_log])
            lo, hi = t_interval(lm)
            blo, bhi = bootstrap_interval(per_log)
            cells.append(f"{lm.mean():+.4f} [{lo:+.4f}, {hi:+.4f}] [{blo:+.4f}, {bhi:+.4f}]")
            worse.append(str(int(np.sum(lm > 0))))
        n_pairs = sum(len(pairs[key]) for key in keys)
        lines.append(f"| {name} | {len(keys)} / {n_pairs} | " + " | ".join(cells) + f" | {' / '.join(worse)} of {len(keys)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=[], help="family:seed,seed,... (e.g. harsh:4640,4641 narrow:2640)")
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--pipeline-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--base", nargs="*", default=["shadow_max_excess=.inf", "wall_margin_sigmas=0"],
                    help="MultipathConfig fields of the base setting (default: the settings before the rule)")
    ap.add_argument("--rule", nargs="*", default=["shadow_max_excess=3", "wall_margin_sigmas=3"],
                    help="MultipathConfig fields the rule adds on top of the base")
    ap.add_argument("--logs", type=Path, default=Path("/tmp/kept5/logs"), help="where the simulated logs are written")
    ap.add_argument("--json", type=Path, required=True, help="rows (resumed when it exists)")
    ap.add_argument("--out", type=Path, help="write the summary tables here (markdown)")
    a = ap.parse_args()
    rows = json.loads(a.json.read_text()) if a.json.exists() else []
    a.json.parent.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        a.json.write_text(json.dumps(rows, indent=1))

    base, rule = parse_fields(a.base), parse_fields(a.rule)
    for spec in a.runs:
        fam, _, seeds = spec.partition(":")
        for s in seeds.split(","):
            run_log(fam, int(s), a.length, a.pipeline_seeds, base, rule, a.logs, rows, save)
    text = (f"base: MultipathConfig({base or 'defaults'}), rule: {rule}; stmr-csm, {a.length:g} m straight, simulated\n\n"
            + summary(rows))
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
