"""Generate a SUMO highway scene with heterogeneous, labelled drivers.

Writes tracks.npz (our track schema, 10 Hz, observed section only), drivers.csv
(per vehicle: label, drawn IDM/LC2013 parameters, aggressiveness in [0, 1]) and
scene.json (config, distributions, SUMO version, counts) to --out. The same
--seed gives byte-identical files.

Layouts: us101 (5 lanes + auxiliary lane between an on-ramp and an off-ramp,
640 m observed, like NGSIM US-101) and lanedrop (3 lanes dropping to 2).

Example: hit-edge sim --minutes 10 --seed 1
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hit.sim.drivers import DriverConfig
from hit.sim.generate import default_out_dir, generate_scene
from hit.sim.network import LAYOUT_NAMES
from hit.sim.scenario import SceneConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SceneConfig()
    parser.add_argument("--layout", choices=LAYOUT_NAMES, default=d.layout, help="road layout (default %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of SUMO and of the driver/demand draws")
    parser.add_argument("--minutes", type=float, default=d.minutes, help="recorded simulated minutes (default %(default)s)")
    parser.add_argument("--warmup", type=float, default=d.warmup_s, help="simulated seconds before recording starts")
    parser.add_argument("--demand-scale", type=float, default=d.demand_scale, help="multiply every route flow")
    parser.add_argument("--truck-share", type=float, default=d.drivers.truck_share, help="share of trucks")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default runs/sim/<layout>-seed<seed>)")
    parser.add_argument("--keep-fcd", action="store_true", help="also keep SUMO's FCD as fcd.xml.gz")
    parser.add_argument("--workdir", type=Path, default=None, help="keep SUMO's work files (net, routes, FCD) here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    cfg = SceneConfig(layout=args.layout, seed=args.seed, minutes=args.minutes, warmup_s=args.warmup,
                      demand_scale=args.demand_scale, drivers=DriverConfig(truck_share=args.truck_share))
    out = args.out if args.out is not None else default_out_dir(cfg)
    t0 = time.perf_counter()
    res = generate_scene(cfg, out, keep_fcd=args.keep_fcd, progress=not args.no_progress, workdir=args.workdir)
    wall = time.perf_counter() - t0
    c = res.summary["counts"]
    print(f"{cfg.layout} seed {cfg.seed}: {cfg.minutes:g} min recorded, {c['vehicles_drawn']} vehicles drawn, "
          f"{c['tracks']} tracks, {c['rows']} rows, {c['lane_changes']} lane changes, lanes {c['lanes_seen']}, "
          f"mean speed {c['mean_speed_mps']} m/s, labels {c['labels_observed']}")
    print(f"wrote {res.tracks_path}, {res.drivers_path}, {res.scene_path}"
          + (f", {res.fcd_path}" if res.fcd_path else "") + f" in {wall:.1f} s", file=sys.stdout)
    return 0
