"""``fgslam eval EST.tum GT.tum``: Error_X, RMSE_Y, RMSE_θ (seed 000), ATE and RPE of a trajectory."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fgslam.config import to_dict
from fgslam.errors import InputError
from fgslam.io.tum import read_tum_trajectory_file
from fgslam.metrics import associate, ate, rpe, track_errors
from fgslam.outputs import check_complete


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="accuracy of a TUM trajectory against a reference (Error_X, RMSE_Y/theta, ATE, RPE)")
    p.add_argument("estimate", help="estimated trajectory (TUM), or a results folder holding trajectory.tum")
    p.add_argument("reference", help="reference / ground-truth trajectory (TUM)")
    p.add_argument("--track-direction", type=float, default=0.0, help="direction of the track (rad, world frame)")
    p.add_argument("--max-diff", type=float, default=0.01, help="max. time difference to associate poses (s)")
    p.add_argument("--align", action="store_true", help="SE(2)-align the estimate before ATE (as evo_ape --align)")
    p.add_argument("--delta", type=int, default=1, help="RPE step in frames")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_eval)


def evaluate(estimate_path: str, reference_path: str, track_direction: float = 0.0, max_diff: float = 0.01,
             align: bool = False, delta: int = 1) -> dict:
    """All metrics of ``estimate_path`` against ``reference_path`` as a plain dict (metres, radians).

    ``estimate_path`` may be a results folder (its ``trajectory.tum``); a folder of an unfinished run is refused."""
    estimate_path = Path(estimate_path)
    if estimate_path.is_dir():
        check_complete(estimate_path)
        estimate_path = estimate_path / "trajectory.tum"
    else:
        check_complete(estimate_path.parent)
    if not (math.isfinite(max_diff) and max_diff >= 0):
        raise InputError(f"--max-diff must be a finite number >= 0, got {max_diff}")
    if delta < 1:
        raise InputError(f"--delta must be >= 1, got {delta}")
    if not math.isfinite(track_direction):
        raise InputError(f"--track-direction must be finite, got {track_direction}")
    est, ref = associate(read_tum_trajectory_file(estimate_path), read_tum_trajectory_file(reference_path), max_diff)
    if len(est) < 2:
        raise InputError(f"only {len(est)} pose(s) associate within {max_diff} s: too few to evaluate", path=estimate_path)
    track = track_errors(est, ref, track_direction)
    a = ate(est, ref, align=align)
    r = rpe(est, ref, delta=delta)
    return {
        "associated_poses": len(est),
        "track_direction_rad": track_direction,
        "error_x_m": track.error_x,
        "rmse_y_m": track.rmse_y,
        "rmse_theta_rad": track.rmse_theta,
        "ate_aligned": align,
        "ate_translation_m": to_dict(a.translation),
        "ate_rotation_rad": to_dict(a.rotation),
        "rpe_delta_frames": delta,
        "rpe_translation_m": to_dict(r.translation),
        "rpe_rotation_rad": to_dict(r.rotation),
    }


def _eval(args: argparse.Namespace) -> int:
    res = evaluate(args.estimate, args.reference, args.track_direction, args.max_diff, args.align, args.delta)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"associated poses : {res['associated_poses']}")
    print(f"Error_X          : {res['error_x_m']:.4f} m (along {args.track_direction:.4f} rad)")
    print(f"RMSE_Y           : {res['rmse_y_m']:.4f} m")
    print(f"RMSE_theta       : {res['rmse_theta_rad']:.5f} rad")
    print(f"ATE translation  : rmse {res['ate_translation_m']['rmse']:.4f} m, max {res['ate_translation_m']['max']:.4f} m"
          + (" (SE(2)-aligned)" if args.align else ""))
    print(f"RPE translation  : rmse {res['rpe_translation_m']['rmse']:.4f} m per {args.delta} frame(s)")
    print(f"RPE rotation     : rmse {res['rpe_rotation_rad']['rmse']:.5f} rad per {args.delta} frame(s)")
    return 0
