"""One call from a ``SceneConfig`` to the scene's files in an output directory.

Outputs (all byte-identical for the same config and SUMO version):

* ``tracks.npz``  the observed section's FCD as ``Tracks`` (``hit.data.store.save_tracks``),
  10 Hz, our road frame (x lateral to the right, y along the road, metres), ``lane`` =
  section lane counted from the left (0 = leftmost), ``cls`` CAR/TRUCK, ``t`` = SUMO time, s;
* ``drivers.csv``  one row per loaded vehicle: SUMO id, our track id, label, class,
  route, depart time, every drawn parameter, ``aggressiveness`` and ``observed_rows``
  (rows of the vehicle in tracks.npz; 0 if it never reached the section while recorded);
* ``scene.json``  config, layout, driver distributions and score formula, SUMO version,
  counts (vehicles, tracks, rows, lane changes, labels, SUMO's statistics); a family
  scene also has ``"family"`` and ``"layout_params"`` (everything drawn,
  ``hit.sim.families.FamilyParams``), and the ``"family"`` key of ``"config"`` appears
  only then (fixed-layout scene.json bytes are as before families existed);
* ``fcd.xml.gz`` only with ``keep_fcd`` (SUMO's own header carries a date and paths, so
  this file is not reproducible byte for byte and is not part of the compared outputs).

The tracks' source name is ``sumo-<family or layout>-seed<seed>`` (``source_name``).

SUMO's work files (net, routes, raw FCD, stderr) live in a temporary directory that is
removed afterwards, unless ``workdir`` is given.
"""
from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hit.data.store import save_tracks
from hit.schema import Tracks
from hit.sim import drivers as drv
from hit.sim.convert import fcd_to_tracks, finish_scene_tracks, to_road_frame, track_id_of
from hit.sim.network import LANE_WIDTH
from hit.sim.runner import FCD_ATTRIBUTES, SumoRun, run_scene
from hit.sim.scenario import SceneConfig

DRIVER_COLUMNS = (["sumo_id", "track_id", "label", "vehicle_class", "route", "depart_s", "length_m", "width_m",
                   "max_speed_mps"] + list(drv.PARAMETERS) + ["aggressiveness", "observed_rows"])


@dataclass(frozen=True)
class SceneResult:
    out_dir: Path
    tracks_path: Path
    drivers_path: Path
    scene_path: Path
    fcd_path: Path | None
    tracks: Tracks
    summary: dict


def default_out_dir(cfg: SceneConfig) -> Path:
    """``runs/sim/<layout>-seed<seed>``, or ``runs/sim/family-<family>-seed<seed>`` for a family
    scene (relative to the current directory)."""
    if cfg.family is not None:
        return Path("runs") / "sim" / f"family-{cfg.family}-seed{cfg.seed}"
    return Path("runs") / "sim" / f"{cfg.layout}-seed{cfg.seed}"


def source_name(cfg: SceneConfig) -> str:
    """The tracks' source name: ``sumo-<family>-seed<seed>``, or ``sumo-<layout>-seed<seed>``."""
    return f"sumo-{cfg.family if cfg.family is not None else cfg.layout}-seed{cfg.seed}"


def generate_scene(cfg: SceneConfig, out_dir: Path | None = None, keep_fcd: bool = False,
                   progress: bool = True, workdir: Path | None = None) -> SceneResult:
    """Simulate ``cfg`` and write tracks.npz, drivers.csv, scene.json (and fcd.xml.gz) to ``out_dir``."""
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(cfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="hit-sim-")
        workdir = Path(tmp.name)
    try:
        run = run_scene(cfg, Path(workdir), progress=progress)
        tracks = _tracks_of(run, cfg)
        fcd_out = None
        if keep_fcd:
            fcd_out = out_dir / "fcd.xml.gz"
            with open(run.fcd_path, "rb") as src, open(fcd_out, "wb") as raw, \
                    gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as dst:
                shutil.copyfileobj(src, dst)
    finally:
        if tmp is not None:
            tmp.cleanup()
    tracks_path = save_tracks(out_dir / "tracks.npz", tracks)
    rows_per_track = dict(zip(*np.unique(tracks.track_id, return_counts=True)))
    drivers_path = out_dir / "drivers.csv"
    drivers_path.write_bytes(drivers_csv(run, rows_per_track).encode())
    summary = scene_summary(cfg, run, tracks)
    scene_path = out_dir / "scene.json"
    scene_path.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return SceneResult(out_dir, tracks_path, drivers_path, scene_path, fcd_out, tracks, summary)


def _tracks_of(run: SumoRun, cfg: SceneConfig) -> Tracks:
    lengths = {f"t{v.vid}": v.driver.length for v in run.vehicles}
    widths = {f"t{v.vid}": v.driver.width for v in run.vehicles}
    trucks = {f"t{v.vid}" for v in run.vehicles if v.driver.is_truck}
    raw = fcd_to_tracks(run.fcd_path, lengths, widths, trucks, source_name(cfg))
    return finish_scene_tracks(to_road_frame(raw, run.layout.bend), cfg.warmup_s, run.layout.observed_x)


def drivers_csv(run: SumoRun, rows_per_track: dict) -> str:
    """drivers.csv text; floats with fixed decimals so the bytes are reproducible."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(DRIVER_COLUMNS)
    for v in run.vehicles:
        d = v.driver
        tid = track_id_of(v.vid)
        w.writerow([v.vid, tid, d.label, "truck" if d.is_truck else "car", v.route, f"{v.depart:.1f}",
                    f"{d.length:.2f}", f"{d.width:.2f}", f"{d.max_speed:.2f}"]
                   + [f"{d.params[p]:.4f}" for p in drv.PARAMETERS]
                   + [f"{d.aggressiveness:.6f}", int(rows_per_track.get(tid, 0))])
    return buf.getvalue()


def count_lane_changes(tracks: Tracks) -> int:
    """Lane index changes between consecutive rows of the same track (tracks sorted)."""
    if len(tracks) < 2:
        return 0
    same = np.diff(tracks.track_id) == 0
    return int(np.count_nonzero(same & (np.diff(tracks.lane) != 0)))


def scene_summary(cfg: SceneConfig, run: SumoRun, tracks: Tracks) -> dict:
    """The scene.json content (deterministic: no wall times, no paths)."""
    observed = set(int(i) for i in np.unique(tracks.track_id))
    labels: dict[str, int] = {}
    labels_obs: dict[str, int] = {}
    for v in run.vehicles:
        labels[v.driver.label] = labels.get(v.driver.label, 0) + 1
        if track_id_of(v.vid) in observed:
            labels_obs[v.driver.label] = labels_obs.get(v.driver.label, 0) + 1
    aggr = np.array([v.driver.aggressiveness for v in run.vehicles if track_id_of(v.vid) in observed])
    speed = np.hypot(tracks.vx, tracks.vy)
    config = dataclasses.asdict(cfg)
    if cfg.family is None:
        del config["family"]
    frame = ("x lateral (m, to the driver's right, 0 = left road border), y along the road (m, "
             "= SUMO x), centre of the vehicle; t = SUMO simulation time (s), recorded from the end "
             "of the warm-up; lane = section lane from the left (0 = leftmost, width "
             f"{LANE_WIDTH} m)")
    if not run.layout.bend.straight:
        frame += ("; the road lies on an arc (layout_params): positions mapped back by the exact inverse "
                  "of the bend (y = arc length of the mainline centre line), velocity, acceleration and "
                  "heading rotated by the local road heading (hit.sim.convert.to_road_frame)")
    summary = {
        "layout": cfg.layout, "seed": cfg.seed, "minutes": cfg.minutes,
        "config": config,
        "sumo_version": run.sumo_version,
        "converter": "hit.data.loaders.sumo_fcd.load_sumo_fcd(road_axis='x') + hit.sim.convert.finish_scene_tracks",
        "frame": frame,
        "fcd_attributes": FCD_ATTRIBUTES,
        "layout_detail": {
            "observed_edges": list(run.layout.observed_edges), "observed_x_m": list(run.layout.observed_x),
            "lanes_max": run.layout.n_lanes_max,
            "routes": {k: list(v) for k, v in run.layout.routes.items()},
            "route_flows_veh_per_h": {k: round(v * cfg.demand_scale, 3) for k, v in run.layout.route_flows.items()},
            **({"depart_lanes": dict(run.layout.depart_lanes)} if run.layout.depart_lanes else {}),
        },
        "drivers": {
            "types": list(drv.DRIVER_TYPES), "type_weights": list(run.drivers.type_weights),
            "truck_share": run.drivers.truck_share,
            "parameters": {k: {"bounds": [lo, hi], "unit": u, "mean_by_type": list(drv.TYPE_MEANS[k]),
                               "std_by_type": list(drv.TYPE_STDS[k]),
                               "distribution": "normal clipped to bounds"}
                           for k, (lo, hi, u) in drv.PARAMETERS.items()},
            "aggressiveness_weights": {k: {"weight": w, "sign": s} for k, (w, s) in drv.AGGRESSIVENESS_WEIGHTS.items()},
            "aggressiveness_formula": "sum_k w_k * n_k / sum_k w_k, n_k = (p-lo)/(hi-lo) (sign +1) or 1-(p-lo)/(hi-lo) "
                                      "(sign -1), p = the value given to SUMO",
            "idm_ignores": ["sigma"],
            "truck_scaling": {"accel": 0.5, "decel": 0.8, "speedFactor_max": 0.95,
                              "length_m": drv.TRUCK_LENGTH, "width_m": drv.TRUCK_WIDTH, "max_speed_mps": drv.TRUCK_MAX_SPEED},
        },
        "counts": {
            "vehicles_drawn": len(run.vehicles),
            "trucks_drawn": sum(1 for v in run.vehicles if v.driver.is_truck),
            "labels_drawn": dict(sorted(labels.items())),
            "labels_observed": dict(sorted(labels_obs.items())),
            "tracks": len(observed), "rows": len(tracks),
            "lane_changes": count_lane_changes(tracks),
            "lanes_seen": sorted(int(v) for v in np.unique(tracks.lane)),
            "mean_speed_mps": round(float(speed.mean()), 4) if len(tracks) else None,
            "aggressiveness_observed_mean": round(float(aggr.mean()), 6) if aggr.size else None,
            "sumo": run.stats,
        },
    }
    if cfg.family is not None:
        summary["family"] = cfg.family
        summary["layout_params"] = run.layout_params
    return summary
