"""`hit-edge bag`: rosbag2 bags of Autoware's objects.

    hit-edge bag convert INPUT OUT_BAG [--storage mcap|sqlite3] [--topic TOPIC] [--dbc PATH] [--sensor-id N]
    hit-edge bag info BAG

``convert`` writes any recording hit-edge replays -- NGSIM CSV (``.csv``, ``.csv.gz``), SUMO FCD
(``.xml``), ``.npz`` tracks, an ARS408 CAN log (``.log .asc .blf .trc``, decoded with ``--dbc`` /
``--sensor-id``) -- as ``autoware_perception_msgs/TrackedObjects`` on ``--topic`` (default:
Autoware's tracker output) into a new rosbag2 directory, one message per frame, so that it
replays through ``hit-edge run --source rosbag:OUT_BAG`` or any ROS 2 tool. ``info`` lists the
topics, types and message counts of a bag. See docs/ros2.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .options import TRACKED_TOPIC


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bag_command", required=True, metavar="convert|info")
    c = sub.add_parser("convert", help="a recording -> a TrackedObjects rosbag2 bag",
                       description="Write a recording as autoware_perception_msgs/TrackedObjects into a new bag.")
    c.add_argument("input", help="NGSIM CSV, SUMO FCD .xml, .npz tracks or an ARS408 CAN log (.log .asc .blf .trc)")
    c.add_argument("out", help="the new bag (a rosbag2 directory; must not exist)")
    c.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="storage plugin (default: %(default)s)")
    c.add_argument("--topic", default=TRACKED_TOPIC, help="topic of the messages (default: %(default)s)")
    c.add_argument("--distro", choices=("jazzy", "humble"), default="jazzy",
                   help="type store of the message definitions written into the bag (default: %(default)s)")
    c.add_argument("--dbc", default=None, metavar="PATH", help="ARS408 DBC for CAN logs (default: the shipped one)")
    c.add_argument("--sensor-id", type=int, default=0, metavar="N", help="the ARS408's sensor id, 0..7 (default: 0)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    i = sub.add_parser("info", help="topics, types and message counts of a bag")
    i.add_argument("bag", help="a rosbag2 directory")


def run(args) -> int:
    if args.bag_command == "info":
        return _info(args)
    from transports.replay import CAN_LOG_SUFFIXES, open_replay

    from .bag import convert_recording

    options = {}
    if Path(args.input).suffix.lower() in CAN_LOG_SUFFIXES:
        from transports.can_ars408 import Ars408Config

        options["radar"] = Ars408Config(dbc_path=args.dbc, sensor_id=args.sensor_id)
    src = open_replay(args.input, **options)
    n = convert_recording(src, args.out, storage=args.storage, distro=args.distro, topic=args.topic,
                          progress=not args.no_progress)
    dropped = f"; input dropped {dict(src.dropped)}" if src.dropped else ""
    print(f"hit-edge bag: wrote {n} TrackedObjects messages on {args.topic} to {args.out} ({args.storage}){dropped}",
          file=sys.stderr)
    return 0


def _info(args) -> int:
    from .bag import _rosbag2

    reader = _rosbag2().Reader(args.bag)
    reader.open()
    try:
        for c in reader.connections:
            print(f"{c.topic}\t{c.msgtype}\t{c.msgcount}")
    finally:
        reader.close()
    return 0
