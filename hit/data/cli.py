"""Inspect datasets and cut paper-protocol windows.

  hit-edge data stats PATH... [--json]     rows, tracks, windows, neighbours per window,
                                           the 9-class maneuver histogram, dropped windows
                                           and skipped rows by reason, per file and in total
  hit-edge data windows PATH... --out FILE.npz
                                           save the windows of all files in one .npz
                                           (read back with hit.data.windows.load_windows)

PATH is any file hit.data.loaders.load understands (NGSIM, highD, SUMO FCD, a
hit-edge tracks .npz). Window options (--stride, --max-neighbors, ...) override the
defaults of hit.data.windows.WindowConfig (the paper / CS-LSTM protocol: 3 s history,
5 s horizon at 0.2 s, K = 24 neighbours within +-27.432 m and one lane either side).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from hit.data import stats as stats_mod
from hit.data.loaders import load
from hit.data.split import SPLIT_MODES, SPLIT_NAMES
from hit.data.windows import WindowConfig, Windows, make_windows, save_windows
from hit.errors import ConfigError


def add_window_arguments(p: argparse.ArgumentParser) -> None:
    """The WindowConfig overrides shared by `data stats` and `data windows`."""
    d = WindowConfig()
    g = p.add_argument_group("window options (defaults: the paper protocol)")
    g.add_argument("--stride", type=int, default=d.stride,
                   help=f"grid steps of {d.dt} s between window start times (default {d.stride})")
    g.add_argument("--max-neighbors", type=int, default=d.max_neighbors,
                   help=f"K, neighbours kept per window, nearest first (default {d.max_neighbors})")
    g.add_argument("--region-along", type=float, default=d.region_along,
                   help=f"neighbour region along the road, +- metres (default {d.region_along})")
    g.add_argument("--region-lateral", type=float, default=d.region_lateral,
                   help=f"neighbour band where lanes are unknown, +- metres (default {d.region_lateral})")
    g.add_argument("--split-by", choices=SPLIT_MODES, default=d.split_by,
                   help="time: each recording's first 60 %% trains, the next 15 %% validates, the last 25 %% "
                        "tests, with a guard gap around each cut (default); vehicle: by vehicle id (windows of "
                        "one period share traffic: flatters a model); train/val/test: the whole file to that "
                        "split (held-out scenes)")
    g.add_argument("--split-fractions", type=_fractions, default=None, metavar="TRAIN,VAL,TEST",
                   help="split shares, e.g. 0.6,0.15,0.25 (default: 0.6,0.15,0.25 by time, 0.7,0.1,0.2 by vehicle)")
    g.add_argument("--guard-s", type=float, default=d.guard_s,
                   help=f"time split: seconds around each cut that belong to no split, at least one window "
                        f"span (default {d.guard_s:g})")
    g.add_argument("--seed", type=int, default=d.seed, help=f"vehicle split seed (default {d.seed})")


def _fractions(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: three comma-separated numbers, e.g. 0.6,0.15,0.25") from None
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: three comma-separated numbers, e.g. 0.6,0.15,0.25")
    return parts


def window_config(args: argparse.Namespace) -> WindowConfig:
    return replace(WindowConfig(), stride=args.stride, max_neighbors=args.max_neighbors,
                   region_along=args.region_along, region_lateral=args.region_lateral, seed=args.seed,
                   split_by=args.split_by, split_fractions=args.split_fractions, guard_s=args.guard_s)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", metavar="{stats,windows}", required=True)
    ps = sub.add_parser("stats", help="print dataset and window statistics",
                        description="Rows, tracks, windows, neighbours per window, maneuver histogram, "
                                    "dropped windows and skipped rows by reason; per file and in total.")
    ps.add_argument("paths", nargs="+", metavar="PATH", help="data files (any format hit.data.loaders knows)")
    ps.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    ps.add_argument("--fmt", default="auto", help="loader format name (default: auto-detect)")
    add_window_arguments(ps)
    pw = sub.add_parser("windows", help="cut windows and save them to one .npz",
                        description="Cut paper-protocol windows from every PATH and save them together.")
    pw.add_argument("paths", nargs="+", metavar="PATH")
    pw.add_argument("--out", required=True, type=Path, help="output .npz")
    pw.add_argument("--fmt", default="auto", help="loader format name (default: auto-detect)")
    add_window_arguments(pw)


def stats_main(paths: list, cfg: WindowConfig, fmt: str = "auto") -> dict:
    """Load each path, cut windows, return ``{"files": [...], "total": {...}, "config": {...}}``."""
    summaries = []
    for p in tqdm(paths, desc="files", unit="file", disable=None if len(paths) > 1 else True):
        tracks, report = load(p, fmt=fmt)
        w = make_windows(tracks, cfg)
        summaries.append(stats_mod.summarize(p, tracks, report, w, cfg.dt, cfg.time_tol))
        del w
    return {
        "config": {"dt": cfg.dt, "hist_steps": cfg.hist_steps, "fut_steps": cfg.fut_steps,
                   "max_neighbors": cfg.max_neighbors, "stride": cfg.stride},
        "files": [stats_mod.to_dict(s) for s in summaries],
        "total": stats_mod.to_dict(stats_mod.total(summaries)),
    }


def windows_main(paths: list, cfg: WindowConfig, out: Path, fmt: str = "auto") -> Windows:
    parts = []
    for p in paths:
        tracks, _report = load(p, fmt=fmt)
        parts.append(make_windows(tracks, cfg))
    w = Windows.concat(parts)
    save_windows(out, w)
    return w


def run(args: argparse.Namespace) -> int:
    cfg = window_config(args)
    if args.data_command == "stats":
        result = stats_main(args.paths, cfg, args.fmt)
        if args.json:
            json.dump(result, sys.stdout, indent=1)
            sys.stdout.write("\n")
        else:
            c = result["config"]
            print(f"windows: {c['hist_steps']} history + {c['fut_steps']} future steps at {c['dt']} s, "
                  f"K = {c['max_neighbors']}, stride {c['stride']}")
            blocks = result["files"] + ([result["total"]] if len(result["files"]) > 1 else [])
            print("\n".join(stats_mod.format_text(b) for b in blocks))
        return 0
    if args.data_command == "windows":
        w = windows_main(args.paths, cfg, args.out, args.fmt)
        print(f"{len(w):,} windows from {len(args.paths)} file(s) -> {args.out} (split by {cfg.split_by}: "
              f"{', '.join(f'{n} {int((w.split == i).sum()):,}' for i, n in enumerate(SPLIT_NAMES))}) "
              f"(dropped: {', '.join(f'{k} {v}' for k, v in w.drops.items()) or 'none'})")
        return 0
    raise ConfigError(f"unknown data command {args.data_command!r}")
