"""Generate a SUMO highway scene with heterogeneous, labelled drivers.

Writes tracks.npz (our track schema, 10 Hz, observed section only), drivers.csv
(per vehicle: label, drawn IDM/LC2013 parameters, aggressiveness in [0, 1]) and
scene.json (config, distributions, SUMO version, counts) to --out. The same
--seed gives byte-identical files.

Fixed layouts (--layout): us101 (5 lanes + auxiliary lane between an on-ramp and an
off-ramp, 640 m observed, like NGSIM US-101) and lanedrop (3 lanes dropping to 2).

Randomized layouts (--family, instead of --layout): weave, merge, diverge, lanedrop. The
seed draws the layout (2-5 lanes, lanedrop 3-5; 80-130 km/h; straight or an arc of radius 600-3000 m;
ramp and lane positions), the demand (free flow to stop-and-go, optional downstream
bottleneck), the truck share (0-20 %) and the driver mix; scene.json records the draw
under "layout_params". See docs/sim.md.

Examples: hit-edge sim --minutes 10 --seed 1
          hit-edge sim --family merge --seed 7 --minutes 8 --out runs/sim/merge-7
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hit.errors import ConfigError
from hit.sim.drivers import DriverConfig
from hit.sim.families import FAMILIES
from hit.sim.generate import default_out_dir, generate_scene
from hit.sim.network import LAYOUT_NAMES
from hit.sim.scenario import SceneConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SceneConfig()
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--layout", choices=LAYOUT_NAMES, default=None,
                       help=f"fixed road layout (default {d.layout})")
    which.add_argument("--family", choices=FAMILIES, default=None,
                       help="randomized road layout drawn from --seed (layout, demand, trucks, driver mix)")
    parser.add_argument("--seed", type=int, default=d.seed,
                        help="seed of SUMO and of the driver/demand draws (and of the layout with --family)")
    parser.add_argument("--minutes", type=float, default=d.minutes, help="recorded simulated minutes (default %(default)s)")
    parser.add_argument("--warmup", type=float, default=d.warmup_s, help="simulated seconds before recording starts")
    parser.add_argument("--demand-scale", type=float, default=d.demand_scale, help="multiply every route flow")
    parser.add_argument("--truck-share", type=float, default=None,
                        help=f"share of trucks (default {d.drivers.truck_share}; not with --family, which draws it)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default runs/sim/<layout>-seed<seed>, "
                             "runs/sim/family-<family>-seed<seed>)")
    parser.add_argument("--keep-fcd", action="store_true", help="also keep SUMO's FCD as fcd.xml.gz")
    parser.add_argument("--workdir", type=Path, default=None, help="keep SUMO's work files (net, routes, FCD) here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.family is not None:
        if args.truck_share is not None:
            raise ConfigError("--truck-share cannot be combined with --family: the family draws the truck share")
        cfg = SceneConfig(family=args.family, seed=args.seed, minutes=args.minutes, warmup_s=args.warmup,
                          demand_scale=args.demand_scale)
    else:
        drivers = DriverConfig() if args.truck_share is None else DriverConfig(truck_share=args.truck_share)
        cfg = SceneConfig(layout=args.layout or SceneConfig().layout, seed=args.seed, minutes=args.minutes,
                          warmup_s=args.warmup, demand_scale=args.demand_scale, drivers=drivers)
    out = args.out if args.out is not None else default_out_dir(cfg)
    t0 = time.perf_counter()
    res = generate_scene(cfg, out, keep_fcd=args.keep_fcd, progress=not args.no_progress, workdir=args.workdir)
    wall = time.perf_counter() - t0
    c = res.summary["counts"]
    what = f"family {cfg.family}" if cfg.family is not None else cfg.layout
    print(f"{what} seed {cfg.seed}: {cfg.minutes:g} min recorded, {c['vehicles_drawn']} vehicles drawn, "
          f"{c['tracks']} tracks, {c['rows']} rows, {c['lane_changes']} lane changes, lanes {c['lanes_seen']}, "
          f"mean speed {c['mean_speed_mps']} m/s, labels {c['labels_observed']}")
    print(f"wrote {res.tracks_path}, {res.drivers_path}, {res.scene_path}"
          + (f", {res.fcd_path}" if res.fcd_path else "") + f" in {wall:.1f} s", file=sys.stdout)
    return 0
