"""Two-sensor scanners on named scene families (issue 17): map F1 per technique (lateration, ASR ≈ 0, calibrated ASR
with the learnt and with the nominal calibration), the learnt vs true sensor errors, and SLAM vs odometry.

Run:  python benchmarks/bench_scanner_families.py [--families NAME ...] [--max-poses N] [--scans-per-pose K]
      [--compare own fresh=301,302 [--maps-only]]  (before/after on the same logs; --maps-only: one grid per log)
      [--summary RESULT.json ...]  (one table from earlier --compare --maps-only files)
Writes benchmarks/results/scanner_families.md and scanner_families.json. Everything is simulated
(frontends.sim.hallway.simulate_family_log); the seed of every run is in the table. Defaults may only be chosen on
the tuned-on families; the held-out families are reported, never tuned on (frontends.scanners.families).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dataclasses import replace  # noqa: E402

from fgslam.drivers.hallway import HallwayRunConfig, run_hallway_log  # noqa: E402
from fgslam.io.hallwaylog import read_hallway_log, write_hallway_log  # noqa: E402
from frontends.scanners.families import FAMILIES, Role, family  # noqa: E402
from frontends.sim.hallway import simulate_family_log  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
TECHS = ("lateration", "asr", "asr_calibrated", "asr_calibrated_nominal")
GOAL = {"hallway": 0.80, "room": 0.85}


def _maps_only(c: HallwayRunConfig) -> HallwayRunConfig:
    # without SLAM the grid extent comes from the known poses only, so every maps-only run of a log has the same grid
    return replace(c, slam=replace(c.slam, enabled=False))


def _replay_on_true_poses(log, cfg: HallwayRunConfig):
    """``(slam, known_poses_xyt, spec)``: a maps-only ``ScannerSlam`` (:func:`_maps_only` of ``cfg``) fed every
    revolution of ``log`` at its true poses, and the grid over every technique's points at those poses."""
    from fgslam.drivers.hallway import revolutions
    from fgslam.slam.scanners import TECHNIQUES, ScannerSlam, grid_spec_from_points, to_world
    from frontends.scanners.radar import FmcwRadarModel

    known = log.groundtruth.poses_xyt
    slam = ScannerSlam(_maps_only(cfg), FmcwRadarModel.from_mapping(log.sensor, source=log.source), log.scanner)
    for rev, _, gt in revolutions(log):
        slam.add_revolution(rev, None, gt)
    slam.finish()
    world = [to_world(known[slam.points(t).pose], slam.points(t).points_xy) for t in TECHNIQUES]
    return slam, known, grid_spec_from_points(np.vstack(world), known, slam.config.map)


def before_config() -> HallwayRunConfig:
    """main's map settings before branch ghost: calibrated ASR with the 0.2 m occupied band of the other techniques."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, asr_calibrated_thickness=c.map.ism.thickness))


def auto_support_config() -> HallwayRunConfig:
    """The defaults with the opt-in automatic support occluder of calibrated ASR (``map.support_auto``)."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, support_auto=True))


def main_maps_config() -> HallwayRunConfig:
    """main's map settings at c9337d6 (the one-cell band, no component rules, support occluder off)."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, min_component_cells=0, support_asr_calibrated=False, support_auto=False,
                                  support_min_component=0, wall_bridge_gap=0.0))


def pruned_config() -> HallwayRunConfig:
    """A: main's maps with the small-component pruning of calibrated ASR (``map.min_component_cells`` 15)."""
    c = main_maps_config()
    return replace(c, map=replace(c.map, min_component_cells=15))


def pruned_support_config() -> HallwayRunConfig:
    """B: A with the support occluder forced on, solid cells only in occupied components of >= 20 cells."""
    c = pruned_config()
    return replace(c, map=replace(c.map, support_asr_calibrated=True, support_min_component=20))


def support_config() -> HallwayRunConfig:
    """C: main's maps with the support occluder forced on, solid cells only in components of >= 20 cells (no pruning)."""
    c = main_maps_config()
    return replace(c, map=replace(c.map, support_asr_calibrated=True, support_min_component=20))


MAPS_CONFIGS = {"A": (pruned_config, "A pruned"), "B": (pruned_support_config, "B (A + support, components >= 20)"),
                "C": (support_config, "C (support, components >= 20, no pruning)")}
MAPS_PAIR = ["A", "B"]  # the two map settings compared with main's in --maps-only (--maps-configs)


def tried_slam_config() -> HallwayRunConfig:
    """The matcher at T = 5 without its self-calibration (best on the tuned-on hallway; tried, not the default)."""
    c = HallwayRunConfig()
    return replace(c, slam=replace(c.slam, temperature=5.0, matcher_self_calibrate=False))


def run_one(name: str, seed: int, max_poses: int, scans: int, cache: Path | None = None,
            config: HallwayRunConfig | None = None) -> dict:
    t0 = time.perf_counter()
    where = cache / f"{name}_{seed}" if cache is not None else None
    if where is not None and (where / "meta.yaml").is_file() and max_poses == 0 and scans == 2:
        log = read_hallway_log(where)  # the same simulation, written earlier by this script
    else:
        log = simulate_family_log(name, seed, max_poses=max_poses, scans_per_pose=scans)
        if where is not None and max_poses == 0 and scans == 2:
            write_hallway_log(where, log)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = run_hallway_log(log, config)
    t_run = time.perf_counter() - t0
    m = res.metrics
    fam = family(name)
    row = {"family": name, "kind": fam.kind, "role": fam.role.value, "seed": seed, "poses": log.n_poses,
           "rows": log.n_rows, "sim_s": round(t_sim, 1), "run_s": round(t_run, 1)}
    for t in TECHS:
        row[f"f1_{t}"] = m[t]["f1"]
        row[f"precision_{t}"] = m[t]["precision"]
        row[f"recall_{t}"] = m[t]["recall"]
    row["mean_wall_distance_lateration"] = m["lateration"]["mean_wall_distance"]
    row["mean_wall_distance_asr"] = m["asr"]["mean_wall_distance"]
    c = m["asr_calibration"]
    row.update({f"cal_{k}": v for k, v in c.items()})
    s = m.get("slam")
    if s is None:
        return row
    row.update({"slam_ate": s["ate_rmse"], "odometry_ate": s["odometry"]["ate_rmse"], "slam_stopped": s["stopped"],
                "slam_reason": s["reason"], "slam_used_matches": s["used_matches"], "slam_steps": s["steps"],
                "slam_rejected_gate": s["rejected_gate"], "slam_rejected_information": s["rejected_information"],
                "consistency_slam": s.get("consistency_slam", float("nan")),
                "consistency_odometry": s.get("consistency_odometry", float("nan")),
                "consistency_pairs": s.get("consistency_pairs", 0)})
    if "slam" not in m:
        print(f"{name} seed {seed} (maps only): F1 lat {row['f1_lateration']:.3f} asr {row['f1_asr']:.3f} cal "
              f"{row['f1_asr_calibrated']:.3f}", flush=True)
        return row
    print(f"{name} seed {seed}: {log.n_poses} poses, sim {t_sim:.0f} s, run {t_run:.0f} s; F1 lat {row['f1_lateration']:.3f} "
          f"asr {row['f1_asr']:.3f} cal {row['f1_asr_calibrated']:.3f} (nominal {row['f1_asr_calibrated_nominal']:.3f}); "
          f"boresight {c['boresight_error_deg']:+.2f} (true {c['true_boresight_error_deg']:+.2f}) gain "
          f"{c['gain_mismatch_db']:+.2f} (true {c['true_gain_mismatch_db']:+.2f}); SLAM {s['ate_rmse']:.3f} vs odometry "
          f"{s['odometry']['ate_rmse']:.3f} m{' (stopped)' if s['stopped'] else ''}", flush=True)
    return row


def _fmt(v: float) -> str:
    return f"{v:.3f}"


def table(rows: list[dict], cmd: str) -> str:
    lines = [
        "# Two-sensor scanners on scene families (simulated)", "",
        f"Command: `{cmd}`", "",
        "All numbers simulated (`frontends.sim.hallway.simulate_family_log`, seeds in the table). F1: plain 0.2 m "
        "tolerance on cell centres, precision over every occupied cell of the map, recall over the true geometry "
        "visible within 4 m of a scan pose; grid extent from the measurements. `ASR-cal` uses the calibration "
        "learnt from the log (sensor 1's boresight and gain, each only when the data support it), `nominal` the "
        "datasheet pair. SLAM: position RMSE against the true poses (m); `stopped` = too few constraints or not "
        "more consistent than odometry (label-free: lateration points of non-adjacent poses within 0.1 m, "
        "`consistency` column = SLAM / odometry), the odometry is returned and flagged.", "",
        "| family | role | seed | poses | F1 lateration | F1 ASR≈0 | F1 ASR-cal (learnt) | F1 ASR-cal (nominal) | "
        "better | ASR > lateration? | boresight est / true (deg) | gain est / true (dB) | calibration used | "
        "SLAM / odometry RMSE (m) | consistency SLAM / odometry | SLAM |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = {t: r[f"f1_{t}"] for t in ("lateration", "asr", "asr_calibrated")}
        best = max(f, key=f.get)
        used = "+".join([k for k, u in (("boresight", r["cal_boresight_used"]), ("gain", r["cal_gain_used"])) if u]) or "none"
        slam = "stopped" if r["slam_stopped"] else ("better" if r["slam_ate"] < r["odometry_ate"] else "WORSE")
        lines.append(
            f"| {r['family']} | {r['role']} | {r['seed']} | {r['poses']} | {_fmt(r['f1_lateration'])} | {_fmt(r['f1_asr'])} | "
            f"{_fmt(r['f1_asr_calibrated'])} | {_fmt(r['f1_asr_calibrated_nominal'])} | {best} | "
            f"{'yes' if r['f1_asr'] > r['f1_lateration'] else 'no'} ({r['f1_asr'] - r['f1_lateration']:+.3f}) | "
            f"{r['cal_boresight_error_deg']:+.2f} / {r['cal_true_boresight_error_deg']:+.2f} | "
            f"{r['cal_gain_mismatch_db']:+.2f} / {r['cal_true_gain_mismatch_db']:+.2f} | {used} | "
            f"{r['slam_ate']:.3f} / {r['odometry_ate']:.3f} | {r['consistency_slam']:.3f} / "
            f"{r['consistency_odometry']:.3f} | {slam} |")
    lines += ["", "Per family (mean over its seeds):", "",
              "| family | role | F1 lateration | F1 ASR≈0 | F1 ASR-cal | F1 ASR-cal nominal | best technique F1 | goal | "
              "paper's claim ASR > lateration | SLAM / odometry RMSE (m) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for fam in FAMILIES:
        rs = [r for r in rows if r["family"] == fam.name]
        if not rs:
            continue
        mean = {t: float(np.mean([r[f"f1_{t}"] for r in rs])) for t in TECHS}
        best_t = max(("lateration", "asr", "asr_calibrated"), key=lambda t: mean[t])
        goal = GOAL[fam.kind]
        claim = "reproduced" if mean["asr"] > mean["lateration"] else "refuted"
        goal_txt = f">= {goal:.2f}: {'met' if mean[best_t] >= goal else 'NOT met'}" if fam.role is Role.HELD_OUT else "(tuned-on)"
        lines.append(
            f"| {fam.name} | {fam.role.value} | {mean['lateration']:.3f} | {mean['asr']:.3f} | {mean['asr_calibrated']:.3f} | "
            f"{mean['asr_calibrated_nominal']:.3f} | {mean[best_t]:.3f} ({best_t}) | {goal_txt} | {claim} "
            f"({mean['asr'] - mean['lateration']:+.3f}) | {np.mean([r['slam_ate'] for r in rs]):.3f} / "
            f"{np.mean([r['odometry_ate'] for r in rs]):.3f} |")
    stopped = [r for r in rows if r["slam_stopped"]]
    if stopped:
        lines += ["", "SLAM stopped (odometry returned and flagged in report.json):", ""]
        lines += [f"- {r['family']} seed {r['seed']}: {r['slam_reason']}" for r in stopped]
    lines += ["", "Calibration reasons:", ""]
    lines += [f"- {r['family']} seed {r['seed']}: {r['cal_reason']}" for r in rows]
    return "\n".join(lines) + "\n"


def _tried(r: dict) -> dict:
    return {k[len("tried_"):]: v for k, v in r.items() if k.startswith("tried_")}


def _slam_word(r: dict) -> str:
    return "stopped" if r["slam_stopped"] else ("better" if r["slam_ate"] < r["odometry_ate"] else "WORSE")


def _by_family(runs: list[tuple[str, dict, dict, dict]]) -> dict:
    """The (before, after, tried) triples of ``runs`` grouped by (family, seed group), in first-seen order."""
    groups: dict = {}
    for grp, b, a, t in runs:
        groups.setdefault((a["family"], grp), []).append((b, a, t))
    return groups


def _mean_worst(rs: list[tuple[dict, dict, dict]], key: str, which: int) -> tuple[float, float]:
    """Mean and worst (min) of ``key`` over the runs ``rs``, from their ``which``-th result (0 before, 1 after, 2 tried)."""
    v = [r[which][key] for r in rs]
    return float(np.mean(v)), float(np.min(v))


def compare_table(runs: list[tuple[str, dict, dict, dict]], cmd: str) -> str:
    if any("slam_ate" not in r[1] for r in runs):
        return _compare_maps_table(runs, cmd)
    """Before (main) / after (this branch) per run and per family x seed group, plus the tried calibrated-ASR
    support occluder. ``runs``: (seed group, before row, after row, tried row)."""
    lines = [f"Command: `{cmd}`", "",
             "| family | role | seeds | seed | F1 lat before/after | P/R lat after | F1 ASR≈0 before/after | "
             "F1 ASR-cal before/after | P/R ASR-cal after | F1 ASR-cal + auto support (opt-in) | "
             "SLAM / odometry RMSE (m), default (= main) | SLAM default | used matches | SLAM T=5 no self-cal (tried) | "
             "tried | used matches tried |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for grp, b, a, t in runs:
        lines.append(
            f"| {a['family']} | {a['role']} | {grp} | {a['seed']} | {b['f1_lateration']:.3f} / {a['f1_lateration']:.3f} | "
            f"{a['precision_lateration']:.2f} / {a['recall_lateration']:.2f} | {b['f1_asr']:.3f} / {a['f1_asr']:.3f} | "
            f"{b['f1_asr_calibrated']:.3f} / {a['f1_asr_calibrated']:.3f} | {a['precision_asr_calibrated']:.2f} / "
            f"{a['recall_asr_calibrated']:.2f} | {t['f1_asr_calibrated']:.3f} | {a['slam_ate']:.3f} / {a['odometry_ate']:.3f} | "
            f"{_slam_word(a)} | {a['slam_used_matches']}/{a['slam_steps']} | {a['tried_slam_ate']:.3f} / "
            f"{a['tried_odometry_ate']:.3f} | {_slam_word(_tried(a))} | {a['tried_slam_used_matches']}/{a['tried_slam_steps']} |")
    lines += ["", "Per family and seed group (mean, worst = min over seeds; best technique by mean F1 after):", "",
              "| family | role | seeds | F1 lat before -> after (worst) | F1 ASR≈0 before -> after (worst) | "
              "F1 ASR-cal before -> after (worst) | ASR-cal + auto support (opt-in) | best after | goal | "
              "paper's claim ASR≈0 > lateration (after) | SLAM default: better / stopped / WORSE (tried T=5) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (fam_name, grp), rs in _by_family(runs).items():
        fam = family(fam_name)
        mm = functools.partial(_mean_worst, rs)

        cells = []
        for key in ("f1_lateration", "f1_asr", "f1_asr_calibrated"):
            (mb, _), (ma, wa) = mm(key, 0), mm(key, 1)
            cells.append(f"{mb:.3f} -> {ma:.3f} ({wa:.3f})")
        mt, wt = mm("f1_asr_calibrated", 2)
        after = {t: mm(f"f1_{t}", 1)[0] for t in ("lateration", "asr", "asr_calibrated")}
        best = max(after, key=after.get)
        goal = GOAL[fam.kind]
        goal_txt = (f">= {goal:.2f}: {'met' if after[best] >= goal else 'NOT met'}" if fam.role is Role.HELD_OUT
                    else "(tuned-on family)")
        diff = after["asr"] - after["lateration"]
        claim = f"{'reproduced' if diff > 0 else 'refuted'} ({diff:+.3f})"
        words_a = [_slam_word(r[1]) for r in rs]
        words_b = [_slam_word(_tried(r[1])) for r in rs]
        sl = (f"{words_a.count('better')} / {words_a.count('stopped')} / {words_a.count('WORSE')} "
              f"({words_b.count('better')} / {words_b.count('stopped')} / {words_b.count('WORSE')})")
        lines.append(f"| {fam_name} | {fam.role.value} | {grp} | {' | '.join(cells)} | {mt:.3f} ({wt:.3f}) | "
                     f"{after[best]:.3f} ({best}) | {goal_txt} | {claim} | {sl} |")
    stopped = [(grp, a) for grp, b, a, t in runs if a["slam_stopped"]]
    if stopped:
        lines += ["", "SLAM stopped with the default (odometry returned and flagged):", ""]
        lines += [f"- {a['family']} seed {a['seed']}: {a['slam_reason']}" for grp, a in stopped]
    return "\n".join(lines) + "\n"


def _compare_maps_table(runs: list[tuple[str, dict, dict, dict]], cmd: str) -> str:
    """Maps only: calibrated ASR with main's map settings / A (small-component pruning) / B (A + the support
    occluder restricted to large components), per run and per family x seed group, with each run's ASR≈0 ghost
    share. Lateration and ASR≈0 are the same in all three (the rules are for calibrated ASR only)."""
    lines = [f"Command: `{cmd}`", "",
             f"| family | role | seeds | seed | F1 lat | P/R lat | F1 ASR≈0 | P/R ASR≈0 | F1 ASR-cal main / {MAPS_CONFIGS[MAPS_PAIR[0]][1]} | "
             f"P/R ASR-cal main -> {MAPS_PAIR[0]} | F1 ASR-cal {MAPS_CONFIGS[MAPS_PAIR[1]][1]} | P/R ASR-cal {MAPS_PAIR[1]} | "
             "ghost share (ASR≈0) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for grp, b, a, t in runs:
        lines.append(
            f"| {a['family']} | {a['role']} | {grp} | {a['seed']} | {a['f1_lateration']:.3f} | "
            f"{a['precision_lateration']:.2f}/{a['recall_lateration']:.2f} | {a['f1_asr']:.3f} | "
            f"{a['precision_asr']:.2f}/{a['recall_asr']:.2f} | {b['f1_asr_calibrated']:.3f} / {a['f1_asr_calibrated']:.3f} | "
            f"{b['precision_asr_calibrated']:.2f}/{b['recall_asr_calibrated']:.2f} -> "
            f"{a['precision_asr_calibrated']:.2f}/{a['recall_asr_calibrated']:.2f} | {t['f1_asr_calibrated']:.3f} | "
            f"{t['precision_asr_calibrated']:.2f}/{t['recall_asr_calibrated']:.2f} | {t.get('ghost_share', float('nan')):.3f} |")
    return "\n".join(lines) + "\n\nPer family and seed group:\n\n" + summary_rows(runs, "")


def summary_rows(runs: list[tuple[str, dict, dict, dict]], kind: str) -> str:
    """Per family and seed group: mean (worst = min over the seeds) F1 and mean precision / recall of every
    technique with the defaults, calibrated ASR with main's settings and with the opt-in automatic support occluder,
    the best technique with the defaults, the goal (defaults / opt-in) and the paper's claim (ASR≈0 > lateration)."""
    lines = ["| family | role | seeds |" + (" seen / fresh |" if kind else "") +
             " lateration F1 (worst), P / R | ASR≈0 F1 (worst), P / R | ASR-cal main F1 (worst) | "
             f"ASR-cal {MAPS_CONFIGS[MAPS_PAIR[0]][1]} F1 (worst), P / R | ASR-cal {MAPS_CONFIGS[MAPS_PAIR[1]][1]} F1 (worst), "
             f"P / R | best ({MAPS_PAIR[0]}) | goal (held-out), {MAPS_PAIR[0]} / {MAPS_PAIR[1]} | paper's claim ASR≈0 > lateration |",
             "|---|---|---|" + ("---|" if kind else "") + "---|---|---|---|---|---|---|---|"]
    for (fam_name, grp), rs in _by_family(runs).items():
        fam = family(fam_name)
        mm = functools.partial(_mean_worst, rs)

        def cell(t: str, which: int) -> str:
            m, w = mm(f"f1_{t}", which)
            return f"{m:.3f} ({w:.3f}), {mm(f'precision_{t}', which)[0]:.2f} / {mm(f'recall_{t}', which)[0]:.2f}"

        dflt = {t: mm(f"f1_{t}", 1)[0] for t in ("lateration", "asr", "asr_calibrated")}
        opt = dict(dflt, asr_calibrated=mm("f1_asr_calibrated", 2)[0])
        best = max(dflt, key=dflt.get)
        best_opt = max(opt, key=opt.get)
        goal = GOAL[fam.kind]
        goal_txt = (f">= {goal:.2f}: {'met' if dflt[best] >= goal else 'NOT met'} / "
                    f"{'met' if opt[best_opt] >= goal else 'NOT met'} ({opt[best_opt]:.3f})"
                    if fam.role is Role.HELD_OUT else "(tuned-on family)")
        d = dflt["asr"] - dflt["lateration"]
        mb, wb = mm("f1_asr_calibrated", 0)
        lines.append(f"| {fam_name} | {fam.role.value} | {grp} |" + (f" {kind} |" if kind else "") +
                     f" {cell('lateration', 1)} | {cell('asr', 1)} | {mb:.3f} ({wb:.3f}) | {cell('asr_calibrated', 1)} | "
                     f"{cell('asr_calibrated', 2)} | {dflt[best]:.3f} ({best}) | {goal_txt} | "
                     f"{'reproduced' if d > 0 else 'refuted'} ({d:+.3f}) |")
    return "\n".join(lines) + "\n"


def _cached_log(name: str, seed: int, cache: Path | None):
    """The family's simulated log for ``seed``: read from ``cache/NAME_SEED`` when there, else simulated (and
    written there when ``cache`` is given)."""
    where = cache / f"{name}_{seed}" if cache is not None else None
    if where is not None and (where / "meta.yaml").is_file():
        return read_hallway_log(where)
    log = simulate_family_log(name, seed)
    if where is not None:
        write_hallway_log(where, log)
    return log


def same_grid_maps(name: str, seed: int, cache: Path | None) -> tuple[dict, dict, dict]:
    """One replay of the log (known poses, no SLAM), then the lateration / ASR≈0 / calibrated-ASR maps with main's
    map settings (:func:`main_maps_config`), A (:func:`pruned_config`) and B (:func:`pruned_support_config`), all on ONE grid (extent from the
    known poses' points; a sub-cell shift of the grid alone moves F1 by 0.01-0.04, so configurations are compared
    on the same cells). Rows shaped like :func:`run_one`'s (F1/precision/recall per technique)."""
    from fgslam.slam.scanners import Technique
    from frontends.scanners.evaluate import map_quality

    log = _cached_log(name, seed, cache)
    rows = []
    slam = None
    for cfg in (main_maps_config(), *(MAPS_CONFIGS[k][0]() for k in MAPS_PAIR)):
        if slam is None:
            slam, known, spec = _replay_on_true_poses(log, cfg)
        slam.config = cfg  # the map settings only: the points and the calibration are those of the one replay
        fam = family(name)
        row = {"family": name, "kind": fam.kind, "role": fam.role.value, "seed": seed, "poses": log.n_poses}
        for t in (Technique.LATERATION, Technique.ASR, Technique.ASR_CALIBRATED):
            m = map_quality(spec, slam.map(t, known, spec)[1].probability(), log.scene, known, cfg.evaluation)
            row.update({f"f1_{t.value}": m["f1"], f"precision_{t.value}": m["precision"], f"recall_{t.value}": m["recall"]})
        row["ghost_share"] = slam.ghost_share(known, spec)  # from the ASR≈0 map only
        rows.append(row)
    print(f"{name} seed {seed}: lat {rows[0]['f1_lateration']:.3f}->{rows[1]['f1_lateration']:.3f} asr "
          f"{rows[0]['f1_asr']:.3f}->{rows[1]['f1_asr']:.3f} cal main {rows[0]['f1_asr_calibrated']:.3f} {MAPS_PAIR[0]} "
          f"{rows[1]['f1_asr_calibrated']:.3f} {MAPS_PAIR[1]} {rows[2]['f1_asr_calibrated']:.3f}", flush=True)
    return rows[0], rows[1], rows[2]


def no_wall_config() -> HallwayRunConfig:
    """The defaults before branch scan6: no wall test for calibrated ASR (``map.wall_bridge_gap`` 0)."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, wall_bridge_gap=0.0))


def no_fill_config() -> HallwayRunConfig:
    """The defaults before branch scanmap7: the wall spans only test for ghosts, their gaps are not filled
    (``map.wall_fill_gap`` 0)."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, wall_fill_gap=0.0))


def no_corner_config() -> HallwayRunConfig:
    """The defaults before branch scanmap8: no corner completion (``map.corner_fill_gap`` 0)."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, corner_fill_gap=0.0))


def corner_config() -> HallwayRunConfig:
    """The defaults with the corner completion of calibrated ASR at the gap chosen on the tuned-on families
    (``map.corner_fill_gap`` 2.0 m)."""
    c = HallwayRunConfig()
    return replace(c, map=replace(c.map, corner_fill_gap=2.0))


def wall_maps(name: str, seed: int, cache: Path | None, before=no_wall_config, after=HallwayRunConfig) -> dict:
    """One replay of the log (known poses, no SLAM), then on ONE grid (extent from the known poses' points) the
    lateration and ASR≈0 maps and the calibrated-ASR map with the settings ``before()`` (lateration and ASR≈0 too)
    and with ``after()`` (default: the defaults); F1 / precision / recall of each against the simulator's truth."""
    from fgslam.slam.scanners import Technique
    from frontends.scanners.evaluate import map_quality

    log = _cached_log(name, seed, cache)
    slam, known, spec = _replay_on_true_poses(log, HallwayRunConfig())
    fam = family(name)
    row = {"family": name, "kind": fam.kind, "role": fam.role.value, "seed": seed, "poses": log.n_poses}
    ev = slam.config.evaluation
    for label, cfg, techs in (("before", before(), (Technique.LATERATION, Technique.ASR, Technique.ASR_CALIBRATED)),
                              ("after", after(), (Technique.ASR_CALIBRATED,))):
        slam.config = _maps_only(cfg)
        for t in techs:
            m = map_quality(spec, slam.map(t, known, spec)[1].probability(), log.scene, known, ev)
            key = t.value if t is not Technique.ASR_CALIBRATED else f"{t.value}_{label}"
            row.update({f"f1_{key}": m["f1"], f"precision_{key}": m["precision"], f"recall_{key}": m["recall"]})
    print(f"{name} seed {seed}: lat {row['f1_lateration']:.3f} asr {row['f1_asr']:.3f} cal {row['f1_asr_calibrated_before']:.3f}"
          f" -> {row['f1_asr_calibrated_after']:.3f}", flush=True)
    return row


WALLS_NOTE = ("Simulated (`frontends.sim.hallway.simulate_family_log`, seeds in the table); known poses; F1 against the "
              "simulator's truth (plain 0.2 m tolerance on cell centres, precision over every occupied cell, recall over "
              "the true geometry seen within 4 m of a pose); all maps of a log on one grid. Cells: mean over the seeds "
              "(worst seed). `before` = no wall test (`map.wall_bridge_gap` 0), `now` = the defaults.")
CORNER_NOTE = WALLS_NOTE.replace("no wall test (`map.wall_bridge_gap` 0)",
                                 "no corner completion (`map.corner_fill_gap` 0, the defaults of branch scanmap7)"
                                 ).replace("`now` = the defaults", "`now` = with the corner completion (`map.corner_fill_gap` 2.0)")
FILL_NOTE = WALLS_NOTE.replace("no wall test (`map.wall_bridge_gap` 0)",
                               "the wall test without the span fill (`map.wall_fill_gap` 0, the defaults of branch scan6)")


def walls_table(sets: list[tuple[str, list[dict]]]) -> str:
    """Per family and seed set (``(tag, rows)``, rows of :func:`wall_maps`; the tag is printed after the seeds):
    mean (worst seed) F1 of lateration, ASR≈0 and calibrated ASR before / after the wall
    test, and calibrated ASR's precision / recall before -> after."""
    lines = ["| family | role | seeds | logs | lateration | ASR≈0 | ASR-cal before | ASR-cal now | "
             "ASR-cal precision before -> now | recall before -> now | better technique now vs goal | "
             "ASR≈0 > lateration? |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for tag, rows in sets:
        for fam in FAMILIES:
            rs = [r for r in rows if r["family"] == fam.name]
            if not rs:
                continue
            mw = lambda k: f"{np.mean([r[k] for r in rs]):.3f} ({np.min([r[k] for r in rs]):.3f})"  # noqa: E731
            mean = lambda k: float(np.mean([r[k] for r in rs]))  # noqa: E731
            best = max(("lateration", "asr", "asr_calibrated_after"), key=lambda t: mean(f"f1_{t}"))
            goal = GOAL[fam.kind]
            verdict = (f"{mean(f'f1_{best}'):.3f} {'>=' if mean(f'f1_{best}') >= goal else '<'} {goal:.2f}"
                       + ("" if fam.role is Role.HELD_OUT else " (tuned-on)"))
            d = mean("f1_asr") - mean("f1_lateration")
            lines.append(
                f"| {fam.name} | {fam.role.value} | {','.join(str(r['seed']) for r in rs)}{tag} | {len(rs)} | "
                f"{mw('f1_lateration')} | {mw('f1_asr')} | {mw('f1_asr_calibrated_before')} | "
                f"{mw('f1_asr_calibrated_after')} | {mean('precision_asr_calibrated_before'):.3f} -> "
                f"{mean('precision_asr_calibrated_after'):.3f} | {mean('recall_asr_calibrated_before'):.3f} -> "
                f"{mean('recall_asr_calibrated_after'):.3f} | {verdict} | {'yes' if d > 0 else 'no'} ({d:+.3f}) |")
    return "\n".join(lines) + "\n"


FALSE_KINDS = ("behind a wall", "lamp", "blur near a corner", "blur", "far near a corner", "open")


def false_cell_kinds(cells_xy: np.ndarray, scene, poses_xyt: np.ndarray, tolerance: float) -> np.ndarray:
    """Diagnosis only (uses the simulator's truth): the kind of each false occupied cell centre ``cells_xy (N,2)``
    (farther than ``tolerance`` from the true geometry), in order of precedence: ``lamp`` (within 0.5 m of a point
    target above the scan plane), ``behind a wall`` (no line of sight from any scan pose: double reflections, the
    band beyond a wall), ``blur`` / ``blur near a corner`` (within 2x tolerance of the geometry; within 0.5 m of a
    segment end), ``far near a corner`` (within 0.6 m of a segment end), else ``open`` (sidelobes, speckle,
    double reflections in the open)."""
    from scipy.spatial import cKDTree

    from frontends.scanners.evaluate import truth_distance
    from frontends.scanners.scene import visible_from

    d = truth_distance(cells_xy, scene)
    ends = cKDTree(scene.segments_xy.reshape(-1, 2)).query(cells_xy)[0]
    lamps = scene.points_xyz[np.abs(scene.points_xyz[:, 2]) >= 0.05, :2]
    lamp_d = cKDTree(lamps).query(cells_xy)[0] if len(lamps) else np.full(len(cells_xy), np.inf)
    seen = np.zeros(len(cells_xy), dtype=bool)
    for p in np.asarray(poses_xyt).reshape(-1, 3):
        seen |= visible_from(p[:2], cells_xy, scene.occluding_segments_xy)
    kind = np.full(len(cells_xy), "open", dtype=object)
    kind[ends < 0.6] = "far near a corner"
    kind[d <= 2 * tolerance] = "blur"
    kind[(d <= 2 * tolerance) & (ends < 0.5)] = "blur near a corner"
    kind[~seen] = "behind a wall"
    kind[lamp_d < 0.5] = "lamp"
    return kind


DIAGNOSED = (("main", main_maps_config()), ("A", pruned_config()), ("B", pruned_support_config()),
             ("now", HallwayRunConfig()))  # B = the defaults before the wall test (branch scan6)


def diagnose(name: str, seed: int, cache: Path | None) -> dict:
    """Diagnosis only: per calibrated-ASR map (main / A / B / now, one grid as :func:`same_grid_maps`) the false occupied
    cells by kind (:func:`false_cell_kinds`) and the missed true samples near a segment end (< 0.4 m) or not."""
    from scipy.spatial import cKDTree

    from fgslam.slam.scanners import Technique
    from frontends.scanners.evaluate import truth_distance, truth_samples

    log = _cached_log(name, seed, cache)
    slam, known, spec = _replay_on_true_poses(log, main_maps_config())
    ev = slam.config.evaluation
    truth = truth_samples(log.scene, known, ev)
    near_end = cKDTree(log.scene.segments_xy.reshape(-1, 2)).query(truth)[0] < 0.4
    out = {"family": name, "role": family(name).role.value, "seed": seed}
    for label, cfg in DIAGNOSED:
        slam.config = _maps_only(cfg)
        prob = slam.map(Technique.ASR_CALIBRATED, known, spec)[1].probability().reshape(-1)
        cells = spec.centers_xy().reshape(-1, 2)[prob >= ev.occupied]
        false = truth_distance(cells, log.scene) > ev.tolerance
        kinds = false_cell_kinds(cells[false], log.scene, known, ev.tolerance)
        missed = cKDTree(cells).query(truth)[0] > ev.tolerance
        out[label] = {"occupied": int(len(cells)), "false": int(false.sum()),
                      **{k: int(np.sum(kinds == k)) for k in FALSE_KINDS},
                      "truth": int(len(truth)), "missed": int(missed.sum()), "missed_near_end": int((missed & near_end).sum())}
    print(name, seed, {k: out[k] for k, _ in DIAGNOSED}, flush=True)
    return out


def diagnose_table(rows: list[dict], cmd: str) -> str:
    """Per family (summed over its seeds): false cells by kind as a share of all occupied cells, and missed
    samples, for each map of DIAGNOSED."""
    lines = [f"Command: `{cmd}`", "",
             "Simulated; diagnosis with the simulator's truth (never used by the rules). Share of the occupied cells "
             "of the calibrated-ASR map that are false, by kind (a geometry test against the simulated scene, see "
             "`false_cell_kinds`); missed = true samples with no occupied cell within 0.2 m (of them near a "
             "segment end < 0.4 m).", "",
             "| family | role | seeds | map | occupied | false share | " + " | ".join(FALSE_KINDS) +
             " | missed / truth | missed near a corner |",
             "|---|---|---|---|---|---|" + "---|" * len(FALSE_KINDS) + "---|---|"]
    fams: dict = {}
    for r in rows:
        fams.setdefault(r["family"], []).append(r)
    for fam_name, rs in fams.items():
        for label in [k for k, _ in DIAGNOSED if k in rs[0]]:
            tot = {k: sum(r[label][k] for r in rs) for k in rs[0][label]}
            occ = max(tot["occupied"], 1)
            lines.append(f"| {fam_name} | {rs[0]['role']} | {','.join(str(r['seed']) for r in rs)} | {label} | "
                         f"{tot['occupied']} | {tot['false'] / occ:.3f} | " +
                         " | ".join(f"{tot[k] / occ:.3f}" for k in FALSE_KINDS) +
                         f" | {tot['missed']} / {tot['truth']} | {tot['missed_near_end']} |")
    return "\n".join(lines) + "\n"


def slam_only(name: str, seed: int, cache: Path | None) -> dict:
    """One SLAM replay of the log (front-ends + chain of matches, as ``fgslam run``), then the acceptance of the
    defaults (closures + cross-validation), main's (chain only, used-match count + lateration consistency) and the
    defaults with ``slam.closure_hold_headings`` (``held_*``), with the wall headings (``slam.wall_headings``:
    ``wall_*``) and without them (``nowall_*``) on the same
    online graph; position RMSE of each against the true poses."""
    from fgslam.drivers.hallway import _ate, revolutions
    from fgslam.slam.scanners import ScannerSlam
    from frontends.scanners.radar import FmcwRadarModel

    log = _cached_log(name, seed, cache)
    cfg = HallwayRunConfig()
    slam = ScannerSlam(cfg, FmcwRadarModel.from_mapping(log.sensor, source=log.source), log.scanner)
    t0 = time.process_time()
    for rev, odo, _ in revolutions(log):
        slam.add_revolution(rev, odometry_xyt=odo)
    res = slam.finish()
    cpu = time.process_time() - t0
    gt = log.groundtruth.poses_xyt
    fam = family(name)
    row = {"family": name, "kind": fam.kind, "role": fam.role.value, "seed": seed, "poses": log.n_poses, "cpu_s": cpu,
           "odometry_ate": _ate(log.odometry.poses_xyt, gt)["ate_rmse"], "chain_ate": _ate(slam.trajectory(), gt)["ate_rmse"],
           "slam_ate": _ate(res.slam_poses_xyt, gt)["ate_rmse"], "slam_stopped": res.slam["stopped"],
           "slam_reason": res.slam["reason"], "slam_used_matches": res.slam["used_matches"], "slam_steps": res.slam["steps"],
           "closures": res.slam["closures"], "validation_slam": res.slam.get("validation_slam", float("nan")),
           "validation_odometry": res.slam.get("validation_odometry", float("nan")),
           "odometry_only_poses": res.slam.get("odometry_only_poses", [])}
    old = {"stopped": False, "reason": ""}
    slam.config = replace(cfg, slam=replace(cfg.slam, closures=False, consistency_check=True))
    old_traj = slam._accept(old)
    old_traj = log.odometry.poses_xyt if old["stopped"] else old_traj
    row.update({"main_ate": _ate(old_traj, gt)["ate_rmse"], "main_stopped": old["stopped"], "main_reason": old["reason"]})
    held = {"stopped": False, "reason": ""}
    slam.config = replace(cfg, slam=replace(cfg.slam, closure_hold_headings=True))
    held_traj = slam._accept(held)
    held_traj = log.odometry.poses_xyt if held["stopped"] else held_traj
    row.update({"held_ate": _ate(held_traj, gt)["ate_rmse"], "held_stopped": held["stopped"], "held_reason": held["reason"],
                "held_changed": bool(held.get("headings_held", False) or held["reason"] != row["slam_reason"])})
    for key, on in (("wall", True), ("nowall", False)):  # the wall headings on / off
        w = {"stopped": False, "reason": ""}
        slam.config = replace(cfg, slam=replace(cfg.slam, wall_headings=on))
        w_traj = slam._accept(w)
        w_traj = log.odometry.poses_xyt if w["stopped"] else w_traj
        row.update({f"{key}_ate": _ate(w_traj, gt)["ate_rmse"], f"{key}_stopped": w["stopped"], f"{key}_reason": w["reason"],
                    f"{key}_headings": w.get("wall_headings", 0) if w.get("wall_headings_used") else 0,
                    f"{key}_validation": [w.get("wall_validation_slam"), w.get("wall_validation_odometry"),
                                          w.get("wall_validation_limit")]})
    print(f"{name} seed {seed}: odometry {row['odometry_ate']:.3f} chain {row['chain_ate']:.3f} main {row['main_ate']:.3f}"
          f"{' (stopped)' if old['stopped'] else ''} -> {row['slam_ate']:.3f}{' (stopped)' if row['slam_stopped'] else ''} "
          f"closures {row['closures']} validation {row['validation_slam']:.1f}/{row['validation_odometry']:.1f} "
          f"held {row['held_ate']:.3f}{' (stopped)' if row['held_stopped'] else ''} "
          f"wall headings {row['wall_ate']:.3f}{' (stopped)' if row['wall_stopped'] else ''} "
          f"without {row['nowall_ate']:.3f}{' (stopped)' if row['nowall_stopped'] else ''} "
          f"cpu {cpu:.0f} s", flush=True)
    return row


def _verdict(ate: float, odo: float, stopped: bool) -> str:
    return "fell back" if stopped else ("better" if ate < odo else "WORSE")


def slam_table(rows: list[dict], cmd: str) -> str:
    lines = [f"Command: `{cmd}`", "",
             "Simulated (`frontends.sim.hallway.simulate_family_log`, seeds in the table). Position RMSE (m) against the "
             "true poses, first pose anchored at the odometry's (no alignment). `chain` = the online graph (odometry + "
             "consecutive matches) before any acceptance; `main` = main's acceptance on it (used-match count, lateration "
             "consistency); `now` = the defaults (closures of non-adjacent pose pairs, two-fold cross-validated against "
             "the odometry). `validation` = summed Mahalanobis² of the held-out closures, SLAM / odometry. "
             "`odometry-only poses` = poses no used match and no closure touches (placed by the odometry steps alone). "
             "`without` / `with wall headings` = the acceptance without / with `slam.wall_headings` (headings used, "
             "0 = none or dropped by their validation).", "",
             "| family | role | seed | poses | odometry | chain | main (verdict) | now | now verdict | closures | "
             "validation SLAM / odometry | used matches | odometry-only poses | reason when fallen back | "
             "without wall headings (verdict) | with wall headings (verdict, headings) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        wall = f"{r['wall_ate']:.3f} ({_verdict(r['wall_ate'], r['odometry_ate'], r['wall_stopped'])}, {r['wall_headings']})"
        lines.append(
            f"| {r['family']} | {r['role']} | {r['seed']} | {r['poses']} | {r['odometry_ate']:.3f} | {r['chain_ate']:.3f} | "
            f"{r['main_ate']:.3f} ({_verdict(r['main_ate'], r['odometry_ate'], r['main_stopped'])}) | {r['slam_ate']:.3f} | "
            f"{_verdict(r['slam_ate'], r['odometry_ate'], r['slam_stopped'])} | {r['closures']} | "
            f"{r['validation_slam']:.1f} / {r['validation_odometry']:.1f} | {r['slam_used_matches']}/{r['slam_steps']} | "
            f"{' '.join(map(str, r.get('odometry_only_poses', []))) or '-'} | "
            f"{r['slam_reason'].split(':')[0] if r['slam_stopped'] else ''} | "
            f"{r['nowall_ate']:.3f} ({_verdict(r['nowall_ate'], r['odometry_ate'], r['nowall_stopped'])}) | {wall} |")
    lines += ["", "| role | runs | now: better / fell back / WORSE | main: better / fell back / WORSE | "
              "mean SLAM / odometry where accepted (m) |", "|---|---|---|---|---|"]
    for role in ("tuned-on", "held-out"):
        rs = [r for r in rows if r["role"] == role]
        if not rs:
            continue
        now = [_verdict(r["slam_ate"], r["odometry_ate"], r["slam_stopped"]) for r in rs]
        old = [_verdict(r["main_ate"], r["odometry_ate"], r["main_stopped"]) for r in rs]
        acc = [r for r in rs if not r["slam_stopped"]]
        m = (f"{np.mean([r['slam_ate'] for r in acc]):.3f} / {np.mean([r['odometry_ate'] for r in acc]):.3f}" if acc else "-")
        lines.append(f"| {role} | {len(rs)} | {now.count('better')} / {now.count('fell back')} / {now.count('WORSE')} | "
                     f"{old.count('better')} / {old.count('fell back')} / {old.count('WORSE')} | {m} |")
    return "\n".join(lines) + "\n"


def summary_table(files: list[str]) -> str:
    """One table (:func:`summary_rows`) from ``--compare --maps-only`` result files (``NAME.json``; a name
    containing "fresh" marks its seeds fresh, else seen)."""
    parts = []
    for i, f in enumerate(files):
        runs = [(r["group"], r["before"], r["after"], r["tried"]) for r in json.loads(Path(f).read_text())]
        rows = summary_rows(runs, "fresh" if "fresh" in Path(f).name else "seen").splitlines()
        parts += rows if i == 0 else rows[2:]
    return "\n".join(parts) + "\n"


def _slam_rows(path: str, variant: str = "") -> list[dict]:
    """The rows of a ``--slam-only`` result file (a list of rows, or a dict of seed group -> rows); ``variant``
    (``wall`` / ``nowall``): that acceptance's trajectory, verdict and reason in place of the defaults'."""
    data = json.loads(Path(path).read_text())
    rows = [r for rs in data.values() for r in rs] if isinstance(data, dict) else data
    if variant:
        rows = [{**r, "slam_ate": r[f"{variant}_ate"], "slam_stopped": r[f"{variant}_stopped"],
                 "slam_reason": r[f"{variant}_reason"]} for r in rows]
    return rows


def slam_compare_table(before: list[dict], after: list[dict]) -> str:
    """Before / after counts of the returned SLAM (better / fell back / WORSE than odometry) on the logs both
    ``--slam-only`` result sets hold (matched by family and seed), per role, then per held-out family the runs,
    the counts and the mean position RMSE of the returned trajectory vs the odometry's (all runs and where SLAM was
    returned). Rows of ``after`` without a ``before`` row (fresh seeds) are counted separately."""
    key = lambda r: (r["family"], r["seed"])  # noqa: E731
    old = {key(r): r for r in before}
    word = lambda r: _verdict(r["slam_ate"], r["odometry_ate"], r["slam_stopped"])  # noqa: E731
    lines = ["| role | logs | before: better / fell back / WORSE | after: better / fell back / WORSE | changed |",
             "|---|---|---|---|---|"]
    both = [r for r in after if key(r) in old]
    for role in ("tuned-on", "held-out"):
        rs = [r for r in both if r["role"] == role]
        b = [word(old[key(r)]) for r in rs]
        a = [word(r) for r in rs]
        changed = ", ".join(f"{r['family']} {r['seed']}: {x} -> {y}" for r, x, y in zip(rs, b, a) if x != y) or "-"
        lines.append(f"| {role} | {len(rs)} | {b.count('better')} / {b.count('fell back')} / {b.count('WORSE')} | "
                     f"{a.count('better')} / {a.count('fell back')} / {a.count('WORSE')} | {changed} |")
    fresh = [r for r in after if key(r) not in old]
    for role in ("tuned-on", "held-out"):
        rs = [r for r in fresh if r["role"] == role]
        if rs:
            a = [word(r) for r in rs]
            seeds = ",".join(str(s) for s in sorted({r["seed"] for r in rs}))
            lines.append(f"| {role}, fresh seeds {seeds} (never run before) | {len(rs)} | - | "
                         f"{a.count('better')} / {a.count('fell back')} / {a.count('WORSE')} | - |")
    lines += ["", "| family | role | logs | after: better / fell back / WORSE | mean returned / odometry (m) | "
              "mean SLAM / odometry where SLAM returned (m) | WORSE logs |", "|---|---|---|---|---|---|---|"]
    for name in sorted({r["family"] for r in after}, key=lambda n: (family(n).role.value != "tuned-on", n)):
        rs = [r for r in after if r["family"] == name]
        a = [word(r) for r in rs]
        acc = [r for r in rs if not r["slam_stopped"]]
        m_acc = (f"{np.mean([r['slam_ate'] for r in acc]):.3f} / {np.mean([r['odometry_ate'] for r in acc]):.3f} "
                 f"({len(acc)})" if acc else "-")
        worse = ", ".join(f"{r['seed']} ({r['slam_ate']:.3f} vs {r['odometry_ate']:.3f})" for r in rs if word(r) == "WORSE")
        lines.append(f"| {name} | {rs[0]['role']} | {len(rs)} | {a.count('better')} / {a.count('fell back')} / "
                     f"{a.count('WORSE')} | {np.mean([r['slam_ate'] for r in rs]):.3f} / "
                     f"{np.mean([r['odometry_ate'] for r in rs]):.3f} | {m_acc} | {worse or '-'} |")
    return "\n".join(lines) + "\n"


def slam_family_table(rows: list[dict], label: str) -> str:
    """Per family of ``--slam-only`` rows: logs, SLAM returned and better / returned and WORSE (with the seeds) /
    stopped (count per reason), and the mean returned SLAM vs odometry position RMSE; a last row with the totals."""
    fams: dict = {}
    for r in rows:
        fams.setdefault(r["family"], []).append(r)
    lines = ["| family | role | seeds | logs | SLAM returned, better | returned, WORSE | stopped (reason: count) | "
             "mean returned SLAM / odometry (m) |", "|---|---|---|---|---|---|---|---|"]
    total = {"logs": 0, "better": 0, "worse": 0, "stopped": 0}
    for name in sorted(fams, key=lambda n: (family(n).role.value != "tuned-on", n)):
        rs = fams[name]
        words = [_verdict(r["slam_ate"], r["odometry_ate"], r["slam_stopped"]) for r in rs]
        acc = [r for r in rs if not r["slam_stopped"]]
        reasons: dict = {}
        for r in rs:
            if r["slam_stopped"]:
                key = r["slam_reason"].split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
        worse = ", ".join(f"{r['seed']} ({r['slam_ate']:.3f} vs {r['odometry_ate']:.3f})" for r, w in zip(rs, words) if w == "WORSE")
        mean = (f"{np.mean([r['slam_ate'] for r in acc]):.3f} / {np.mean([r['odometry_ate'] for r in acc]):.3f}" if acc else "-")
        lines.append(f"| {name} | {rs[0]['role']} | {','.join(str(r['seed']) for r in sorted(rs, key=lambda r: r['seed']))} | "
                     f"{len(rs)} | {words.count('better')} | {words.count('WORSE')}{' ' + worse if worse else ''} | "
                     f"{'; '.join(f'{k}: {v}' for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or '-'} | {mean} |")
        for key, word in (("better", "better"), ("worse", "WORSE"), ("stopped", "fell back")):
            total[key] += words.count(word)
        total["logs"] += len(rs)
    lines.append(f"| all | {label} | | {total['logs']} | {total['better']} | {total['worse']} | {total['stopped']} | |")
    return "\n".join(lines) + "\n"


def _write_results(out_arg: str, data, md: str) -> None:
    """``OUT.json`` (the rows) and ``OUT.md`` (the table, with the command that made it), and the table on stdout."""
    out = Path(out_arg)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(data, indent=1, default=float))
    out.with_suffix(".md").write_text(md)
    print(md)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", nargs="+", default=[f.name for f in FAMILIES])
    ap.add_argument("--max-poses", type=int, default=0, help="0 = every pose of the family")
    ap.add_argument("--scans-per-pose", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "scanner_families"))
    ap.add_argument("--cache", default=None, help="directory to keep/reuse the simulated logs (default: none)")
    ap.add_argument("--seeds", nargs="+", type=int, default=None,
                    help="seeds for every family instead of the family's own (e.g. fresh seeds 201 202)")
    ap.add_argument("--simulate-only", action="store_true", help="only write the logs into --cache")
    ap.add_argument("--compare", nargs="+", default=None, metavar="GROUP=SEEDS",
                    help="before/after mode: seed groups, e.g. own fresh=301,302 ('own' = each family's seeds); "
                         "runs main's map settings, the new defaults, the defaults with the opt-in support occluder (maps only, same grid) "
                         "and the default and tried SLAM on the same logs")
    ap.add_argument("--tried-slam", action="store_true", help="without --compare: run the tried SLAM matcher settings")
    ap.add_argument("--maps-only", action="store_true", help="with --compare: the maps only, no SLAM runs")
    ap.add_argument("--maps-configs", nargs=2, default=MAPS_PAIR, choices=sorted(MAPS_CONFIGS),
                    help="with --maps-only: the two calibrated-ASR map settings compared with main's (default A B)")
    ap.add_argument("--slam-only", action="store_true", help="SLAM replays only: odometry / chain / main / defaults")
    ap.add_argument("--walls", action="store_true",
                    help="maps only, one grid: lateration, ASR≈0, calibrated ASR without / with the wall test")
    ap.add_argument("--fill", action="store_true",
                    help="maps only, one grid: lateration, ASR≈0, calibrated ASR without / with the span fill")
    ap.add_argument("--corners", action="store_true",
                    help="maps only, one grid per log: calibrated ASR without / with the corner completion")
    ap.add_argument("--walls-summary", nargs="+", default=None, metavar="JSON",
                    help="only print the family table from earlier --walls result files (no runs)")
    ap.add_argument("--diagnose", action="store_true",
                    help="false cells by kind and missed samples of the calibrated-ASR maps (simulator truth; diagnosis only)")
    ap.add_argument("--summary", nargs="+", default=None, metavar="JSON",
                    help="only print one table from earlier --compare --maps-only result files (no runs)")
    ap.add_argument("--slam-compare", nargs="+", default=None, metavar="JSON",
                    help="only print the before/after SLAM table: the first --slam-only result file is 'before', "
                         "the others 'after' (no runs)")
    ap.add_argument("--slam-summary", nargs="+", default=None, metavar="JSON",
                    help="only print the per-family SLAM table (better / WORSE / stopped by reason) of --slam-only "
                         "result files (no runs); --seeds-label names the group")
    ap.add_argument("--seeds-label", default="", help="with --slam-summary: the label of the totals row")
    ap.add_argument("--slam-variant", default="", choices=["", "wall", "nowall"],
                    help="with --slam-summary: the acceptance with (wall) / without (nowall) the wall headings")
    args = ap.parse_args()
    if args.slam_summary:
        print(slam_family_table([r for f in args.slam_summary for r in _slam_rows(f, args.slam_variant)],
                                args.seeds_label))
        return 0
    if args.slam_compare:
        after = [r for f in args.slam_compare[1:] for r in _slam_rows(f)]
        print(slam_compare_table(_slam_rows(args.slam_compare[0]), after))
        return 0
    if args.summary:
        print(summary_table(args.summary))
        return 0
    if args.walls_summary:  # a file name containing "fresh" marks its seeds as never run before
        print(walls_table([(" (fresh)" if "fresh" in Path(f).name else "", json.loads(Path(f).read_text()))
                           for f in args.walls_summary]))
        return 0
    cache = Path(args.cache) if args.cache else None
    MAPS_PAIR[:] = args.maps_configs
    if args.simulate_only:
        if cache is None:
            ap.error("--simulate-only needs --cache")
        for name in args.families:
            for seed in family(name).seeds:
                if not (cache / f"{name}_{seed}" / "meta.yaml").is_file():
                    write_hallway_log(cache / f"{name}_{seed}", simulate_family_log(name, seed))
                    print(f"simulated {name} seed {seed}", flush=True)
        return 0
    if args.diagnose:
        rows = [diagnose(name, seed, cache) for name in args.families for seed in (args.seeds or family(name).seeds)]
        cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
        _write_results(args.out, rows, diagnose_table(rows, cmd.strip()))
        return 0
    if args.walls:
        rows = [wall_maps(name, seed, cache) for name in args.families for seed in (args.seeds or family(name).seeds)]
        cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
        _write_results(args.out, rows, f"Command: `{cmd.strip()}`\n\n{WALLS_NOTE}\n\n" + walls_table([("", rows)]))
        return 0
    if args.fill:
        rows = [wall_maps(name, seed, cache, no_fill_config) for name in args.families
                for seed in (args.seeds or family(name).seeds)]
        cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
        _write_results(args.out, rows, f"Command: `{cmd.strip()}`\n\n{FILL_NOTE}\n\n" + walls_table([("", rows)]))
        return 0
    if args.corners:
        rows = [wall_maps(name, seed, cache, no_corner_config, corner_config) for name in args.families
                for seed in (args.seeds or family(name).seeds)]
        cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
        _write_results(args.out, rows, f"Command: `{cmd.strip()}`\n\n{CORNER_NOTE}\n\n" + walls_table([("", rows)]))
        return 0
    if args.slam_only:
        rows = [slam_only(name, seed, cache) for name in args.families for seed in (args.seeds or family(name).seeds)]
        cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
        _write_results(args.out, rows, slam_table(rows, cmd.strip()))
        return 0
    if args.compare:
        runs = []
        for spec_ in args.compare:
            grp, _, seeds_txt = spec_.partition("=")
            for name in args.families:
                seeds = family(name).seeds if grp == "own" else tuple(int(x) for x in seeds_txt.split(","))
                for seed in seeds:
                    go = lambda c: run_one(name, seed, args.max_poses, args.scans_per_pose, cache, c)  # noqa: E731
                    if args.maps_only:
                        b, a, t = same_grid_maps(name, seed, cache)
                    else:
                        b, a, t = go(_maps_only(before_config())), go(_maps_only(HallwayRunConfig())), go(_maps_only(auto_support_config()))
                    if not args.maps_only:
                        slam = go(HallwayRunConfig())  # the default SLAM (= main's: the map settings do not reach it)
                        for key in [k for k in slam if k.startswith(("slam_", "odometry_", "consistency_"))]:
                            b[key] = a[key] = slam[key]
                        st = go(tried_slam_config())
                        a.update({f"tried_{k}": v for k, v in st.items() if k.startswith(("slam_", "odometry_", "consistency_"))})
                    label = ",".join(str(x) for x in (family(name).seeds if grp == "own" else seeds))
                    runs.append((label, b, a, t))
        cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
        _write_results(args.out, [{"group": g, "before": b, "after": a, "tried": t} for g, b, a, t in runs],
                       compare_table(runs, cmd.strip()))
        return 0
    rows = []
    for name in args.families:
        for seed in args.seeds or family(name).seeds:
            rows.append(run_one(name, seed, args.max_poses, args.scans_per_pose, cache,
                                tried_slam_config() if args.tried_slam else None))
    cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
    _write_results(args.out, rows, table(rows, cmd.strip()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
