"""``fgslam import bag BAG --topic T --out LOG``: convert a ROS 1/2 bag's radar topic into a radar log."""

from __future__ import annotations

import argparse
import sys

from fgslam.config import from_dict, load_yaml, save_yaml
from fgslam.errors import ConfigError
from fgslam.io.rosbag import FIELD_MAP_KEYS, BagImportConfig, TimeSource, import_bag
from fgslam.outputs import output_dir


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="convert external data (ROS bags) into fgslam logs")
    kinds = p.add_subparsers(dest="source", metavar="SOURCE", required=True)
    b = kinds.add_parser(
        "bag",
        help="ROS 1 .bag or ROS 2 .db3/.mcap bag -> fgslam-radar-log/1 (PointCloud2, RadarScan, Continental ARS)",
    )
    b.add_argument("bag", help="ROS 1 .bag file, or ROS 2 bag directory (or the .db3/.mcap inside it)")
    b.add_argument("--topic", required=True, help="radar topic")
    b.add_argument("--out", required=True, help="output log directory (refused if it holds files, unless --force)")
    b.add_argument("--odom-topic", default=None, help="nav_msgs/Odometry topic -> odometry.tum (one pose per scan)")
    b.add_argument(
        "--field-map",
        default=None,
        metavar="COL=FIELD[,COL=FIELD...]",
        help=f"message field of a column; columns: {', '.join(FIELD_MAP_KEYS)} (e.g. rcs=RCS,doppler=v_r)",
    )
    b.add_argument("--time-source", choices=[t.value for t in TimeSource], default=None,
                   help="message time: header stamp, bag record time, or auto (header unless zero; default)")
    b.add_argument("--min-range", type=float, default=None, help="drop detections closer than this (m)")
    b.add_argument("--max-range", type=float, default=None,
                   help="drop detections farther than this (m); default: the model's datasheet range "
                        "(ARS430: 250 m) or none; 'inf' keeps all")
    b.add_argument("--model", default=None, help="sensor model written to meta.yaml (default from the message package)")
    b.add_argument("--mount", type=float, nargs=3, metavar=("X", "Y", "YAW"), default=None,
                   help="sensor pose in the robot frame (m, m, rad)")
    b.add_argument("--allow-missing", action="store_true", help="write 0 for an rcs/doppler column the message lacks")
    b.add_argument("--config", default=None, help="YAML file with BagImportConfig keys (flags override it)")
    b.add_argument("--force", action="store_true", help="overwrite files in --out")
    b.add_argument("--quiet", action="store_true", help="no summary line")
    b.set_defaults(func=_run)


def parse_field_map(text: str | None) -> dict[str, str]:
    """``"rcs=RCS,doppler=v_r"`` -> ``{"rcs": "RCS", "doppler": "v_r"}``."""
    if not text:
        return {}
    out: dict[str, str] = {}
    for item in text.split(","):
        col, sep, name = item.partition("=")
        if not sep or not col.strip() or not name.strip():
            raise ConfigError(f"--field-map: expected COLUMN=FIELD, got {item!r}")
        out[col.strip()] = name.strip()
    return out


def _run(args: argparse.Namespace) -> int:
    data = load_yaml(args.config) if args.config else {}
    overrides = {
        "odom_topic": args.odom_topic,
        "time_source": args.time_source,
        "min_range": args.min_range,
        "max_range": args.max_range,
        "sensor_model": args.model,
        "mount_xyt": list(args.mount) if args.mount else None,
    }
    data.update({k: v for k, v in overrides.items() if v is not None})
    if args.field_map:
        data["field_map"] = {**(data.get("field_map") or {}), **parse_field_map(args.field_map)}
    if args.allow_missing:
        data["allow_missing"] = True
    config = from_dict(BagImportConfig, data, where="import bag")
    with output_dir(args.out, force=args.force, inputs=[args.bag, args.config]) as tmp:
        result = import_bag(args.bag, args.topic, tmp, config, force=True)
        save_yaml(tmp / "import_config.yaml", config)
    if not args.quiet:
        rate = f"{result.rate_hz:.2f} Hz" if result.rate_hz else "rate unknown"
        print(
            f"{args.out}: {result.n_scans} scans ({rate}), {result.n_detections} detections from "
            f"{result.n_messages} {result.msgtype} messages; dropped {result.n_dropped_range} out of range, "
            f"{result.n_dropped_invalid} invalid, {result.n_scans_dropped} scans"
            + (f"; {result.n_odometry} odometry messages" if result.n_odometry else ""),
            file=sys.stdout,
        )
    return 0
